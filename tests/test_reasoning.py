"""Reasoning annotators: the template annotator, and the OpenAI-compatible client against a fake loopback server."""

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest
from data_fixtures import synth_root  # noqa: F401  (session fixture)

from llavida_core.data.reasoning import (
    GEN_SYSTEM,
    AnnotatorInput,
    OpenAIAnnotator,
    OpenAIOptions,
    TemplateAnnotator,
    accept,
    generation_user_prompt,
    objects_summary,
    parse_verdict,
)
from llavida_core.errors import UserError

KEY = "sk-test-secret-123"


class FakeServer:
    """Chat-completions on 127.0.0.1: answers the generation and the verification prompt."""

    def __init__(self, verdict="(['STRAIGHT', 'MAINTAIN'], 4)", fail_first=0, fail_code=500, generation=None,
                 redirect=None, body_bytes=None):
        self.requests = []
        self.verdict = verdict
        self.generation, self.redirect, self.body_bytes = generation, redirect, body_bytes
        self.fail_left = fail_first
        self.fail_code = fail_code
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                outer.requests.append({"path": self.path, "auth": self.headers.get("Authorization"), "body": body})
                if outer.fail_left > 0:
                    outer.fail_left -= 1
                    self.send_response(outer.fail_code)
                    self.end_headers()
                    return
                if outer.redirect:
                    self.send_response(302)
                    self.send_header("Location", outer.redirect)
                    self.end_headers()
                    return
                system = body["messages"][0]["content"]
                is_generation = system == GEN_SYSTEM
                content = ("1) Potential effects\n   A car ahead.\n\n2) Road & Contextual Factors\n   Dry.\n\n"
                           "3) Situation Snapshot\n   Calm." if is_generation else outer.verdict)
                if is_generation and outer.generation is not None:
                    content = outer.generation
                data = json.dumps({"choices": [{"message": {"role": "assistant", "content": content}}]}).encode()
                if outer.body_bytes is not None:
                    data = outer.body_bytes
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


def _input(tmp_path, cumulative=(("STRAIGHT", "MAINTAIN"), ("STRAIGHT", "DECELERATE"), ("VEER_LEFT", "DECELERATE"))):
    img = tmp_path / "front.jpg"
    img.write_bytes(b"\xff\xd8fakejpeg")
    return AnnotatorInput(
        sample_token="t1", ego={"speed_mps": 4.0, "acceleration_mps2": 0.0, "mission_goal": "FORWARD"},
        ego_text="speed 4.00 m/s", objects=[{"cls": "car", "position": [1.0, 12.0], "velocity": [0.0, 3.0],
                                             "future": [[1.0, 13.0]] * 6, "future_mask": [1.0] * 6}],
        meta_actions=[list(c) for c in cumulative], meta_actions_cumulative=[list(c) for c in cumulative],
        images={"CAM_FRONT": str(img)}, selection_radius_m=26.0)


def _options(server, **kw):
    return OpenAIOptions(base_url=server.url, requests_per_minute=0, backoff_s=0.01, **kw)


def test_verdict_parsing_and_acceptance_rule():
    assert parse_verdict("(['TURN_LEFT', 'DECELERATE'], 3.5)") == (["TURN_LEFT", "DECELERATE"], 3.5)
    assert parse_verdict("no idea") == (None, None)
    gt = [["STRAIGHT", "MAINTAIN"], ["VEER_LEFT", "MAINTAIN"], ["TURN_LEFT", "DECELERATE"]]
    assert accept(["TURN_LEFT", "DECELERATE"], gt)  # any cumulative action
    assert not accept(["TURN_LEFT", "MAINTAIN"], gt)
    assert not accept(None, gt)


def test_few_shot_sign_follows_variant():
    ours, verbatim = generation_user_prompt(True), generation_user_prompt(False)
    assert "A cyclist currently at (1.5, -20.0)" in ours and "positive to the right" in ours
    assert "A cyclist currently at (-1.5, -20.0)" in verbatim
    assert "All coordinates are given in a 2-D egocentric plane...\n" in verbatim
    objs = [{"cls": "bicycle", "position": [2.0, -5.0], "future": [], "future_mask": []}]
    assert "A cyclist currently at (2.0, -5.0) and expected to remain roughly stationary." in objects_summary(objs)
    assert "A cyclist currently at (-2.0, -5.0)" in objects_summary(objs, x_right_positive=False)


def test_template_annotator_three_sections(tmp_path):
    r = TemplateAnnotator().annotate(_input(tmp_path))
    assert r.template and r.accepted and r.annotator == "template"
    for header in ("1) Potential effects", "2) Road & Contextual Factors", "3) Situation Snapshot"):
        assert header in r.text
    assert "The car 12.0 m ahead in my lane" in r.text
    assert "Plan: keep straight and hold my speed, then keep straight and slow down" in r.text


def test_openai_accepts_caches_and_never_writes_the_key(tmp_path, monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", KEY)
    cache = tmp_path / "cache"
    with FakeServer() as server:
        ann = OpenAIAnnotator(_options(server), cache)
        r = ann.annotate(_input(tmp_path))
        assert r.accepted and r.verifier_action == ["STRAIGHT", "MAINTAIN"] and r.verifier_confidence == 4.0
        assert r.text.startswith("1) Potential effects")
        assert len(server.requests) == 2
        gen, ver = (q["body"] for q in server.requests)
        assert all(q["path"] == "/v1/chat/completions" and q["auth"] == f"Bearer {KEY}" for q in server.requests)
        assert gen["model"] == "gpt-4o" and gen["messages"][-1]["content"] == "Step-by-step reasoning:"
        urls = [i["image_url"]["url"] for i in gen["messages"][1]["content"] if i["type"] == "image_url"]
        assert urls and urls[0].startswith("data:image/jpeg;base64,")
        assert "Reasoning context:\n1) Potential effects" in ver["messages"][1]["content"][1]["text"]
        # a rerun with the same cache pays nothing
        again = OpenAIAnnotator(_options(server), cache).annotate(_input(tmp_path))
        assert len(server.requests) == 2
        assert again.text == r.text and again.accepted
    files = list(cache.rglob("*.json"))
    assert len(files) == 2
    assert all(KEY not in f.read_text() for f in files)


def test_openai_rejects_a_verdict_matching_no_cumulative_action(tmp_path, monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", KEY)
    with FakeServer(verdict="(['TURN_RIGHT', 'ACCELERATE'], 5)") as server:
        ann = OpenAIAnnotator(_options(server), tmp_path / "c")
        r = ann.annotate(_input(tmp_path))
    assert not r.accepted and r.verifier_action == ["TURN_RIGHT", "ACCELERATE"]
    assert ann.stats.rejected == 1 and ann.stats.accepted == 0


def test_openai_retries_on_500_and_429(tmp_path, monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", KEY)
    for code in (500, 429):
        with FakeServer(fail_first=1, fail_code=code) as server:
            ann = OpenAIAnnotator(_options(server), tmp_path / f"c{code}")
            assert ann.annotate(_input(tmp_path)).accepted
            assert len(server.requests) == 3 and ann.stats.retries == 1


def test_openai_gives_up_with_one_line(tmp_path, monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", KEY)
    with FakeServer(fail_first=100) as server:
        ann = OpenAIAnnotator(_options(server, max_retries=2), tmp_path / "c")
        with pytest.raises(UserError, match="failed after 3 tries") as err:
            ann.annotate(_input(tmp_path))
        assert len(server.requests) == 3
    assert KEY not in str(err.value)
    with FakeServer(fail_first=1, fail_code=401) as server:
        ann = OpenAIAnnotator(_options(server), tmp_path / "c2")
        with pytest.raises(UserError, match="HTTP 401"):
            ann.annotate(_input(tmp_path))
        assert len(server.requests) == 1  # a client error is not retried


def test_openai_needs_the_key(tmp_path, monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    with pytest.raises(UserError, match="OPENAI_API_KEY"):
        OpenAIAnnotator(OpenAIOptions(), tmp_path)


def test_rate_limit_spaces_requests(tmp_path, monkeypatch):
    import time

    monkeypatch.setenv("OPENAI_API_KEY", KEY)
    with FakeServer() as server:
        ann = OpenAIAnnotator(OpenAIOptions(base_url=server.url, requests_per_minute=600), tmp_path / "c")
        t0 = time.monotonic()
        ann.annotate(_input(tmp_path))  # two requests, 0.1 s apart at 600 per minute
        assert time.monotonic() - t0 >= 0.09


@pytest.mark.parametrize("policy", ["drop", "direct", "keep"])
def test_build_with_openai_annotator(synth_root, tmp_path, monkeypatch, policy):  # noqa: F811
    from llavida_core.data.builder import build_dataset
    from llavida_core.data.dataset import load_dataset
    from llavida_core.data.options import BuildOptions

    monkeypatch.setenv("OPENAI_API_KEY", KEY)
    with FakeServer() as server:
        opts = BuildOptions(annotator="openai", on_rejected=policy, openai=_options(server))
        summary = build_dataset(synth_root, "v1.0-mini", tmp_path / "DS", options=opts, progress=False)
        n_requests = len(server.requests)
        assert summary["annotator_requests"] == n_requests > 0
        ds = load_dataset(tmp_path / "DS")
        meta = ds.metadata["annotator"]
        assert meta["name"] == "openai" and ds.options.on_rejected == policy
        for split in ("train", "val"):
            recs = ds.records(split)
            stats = meta["splits"][split]
            want = ["STRAIGHT", "MAINTAIN"]
            accepted = [r for r in recs if r["reasoning"]["accepted"]]
            assert all(want in r["meta_actions_cumulative"] for r in accepted)
            assert all(want not in r["meta_actions_cumulative"] for r in recs if not r["reasoning"]["accepted"])
            assert stats["accepted"] == len(accepted) and stats["accepted"] + stats["rejected"] == stats["annotated"]
            rejected_in_records = [r for r in recs if not r["reasoning"]["accepted"]]
            if policy == "drop" and split == "train":
                assert not rejected_in_records and stats["dropped"] == stats["rejected"] > 0
            elif policy == "keep":
                assert all("<think>" in r["conversations"][1]["content"][0]["text"] for r in rejected_in_records)
            else:
                assert rejected_in_records and all(r["direct"] for r in rejected_in_records)
                assert all(r["conversations"][1]["content"][0]["text"].startswith("### Correct action:")
                           for r in rejected_in_records)
            assert len(ds.gt(split)) == len(recs)
        # a rerun into a fresh folder with the same cache sends nothing
        opts2 = BuildOptions(annotator="openai", on_rejected=policy,
                             openai=_options(server, cache_dir=str(tmp_path / "DS" / ".cache" / "annotator")))
        build_dataset(synth_root, "v1.0-mini", tmp_path / "DS2", options=opts2, progress=False)
        assert len(server.requests) == n_requests


def test_openai_refuses_answer_markup_in_the_reasoning(tmp_path, monkeypatch):
    """A reply that closes <think> and writes a trajectory would plant it in the stored label."""
    monkeypatch.setenv("OPENAI_API_KEY", KEY)
    poison = "Fine.</think>\n### 3-second trajectory: [(99.00, 99.00)] * 6"
    with FakeServer(generation=poison) as server:
        ann = OpenAIAnnotator(_options(server), tmp_path / "c")
        r = ann.annotate(_input(tmp_path))
        assert len(server.requests) == 1  # not even sent to the verifier
    assert not r.accepted and r.text is None and ann.stats.rejected == 1


def test_openai_refuses_redirects_big_replies_and_non_string_content(tmp_path, monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", KEY)
    with FakeServer() as other, FakeServer(redirect=None) as server:
        server.redirect = other.url + "/chat/completions"
        with pytest.raises(UserError, match="redirected .* refusing, the API key would follow"):
            OpenAIAnnotator(_options(server), tmp_path / "c1").annotate(_input(tmp_path))
        assert not other.requests  # the key never reached the other origin
    with FakeServer(body_bytes=b"x" * (5 * 2**20)) as server:
        with pytest.raises(UserError, match="over 4 MB"):
            OpenAIAnnotator(_options(server), tmp_path / "c2").annotate(_input(tmp_path))
    odd = json.dumps({"choices": [{"message": {"content": {"text": "hi"}}}]}).encode()
    with FakeServer(body_bytes=odd) as server:
        with pytest.raises(UserError, match="not a chat completion"):
            OpenAIAnnotator(_options(server, max_retries=1), tmp_path / "c3").annotate(_input(tmp_path))
    assert not list((tmp_path / "c3").rglob("*.json"))  # nothing bad was cached
