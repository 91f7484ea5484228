"""The stage runner: skip complete stages, atomic stage outputs, resume after a crash, config guard."""

import json

import pytest

from llavida_core.config import resolve
from llavida_core.errors import UserError
from llavida_core.training.pipeline import Pipeline, parse_stages


def _config(**kw):
    return resolve(overrides={"backbone": "qwen25vl", "preset": "test", **kw})


class Boom(Exception):
    pass


def make_stages(calls, fail=None):
    def stage(name):
        def run(ctx):
            calls.append(name)
            (ctx.work / "part.txt").write_text("partial")
            if fail is not None and fail.get(name):
                fail[name] -= 1
                raise Boom(name)
            (ctx.work / "out.json").write_text(json.dumps({"stage": name}))
        return run
    return {n: stage(n) for n in ("build", "sft", "pairs", "tpo", "eval")}


def test_runs_in_order_then_skips_complete_stages(tmp_path):
    calls = []
    p = Pipeline(tmp_path / "run", _config(), make_stages(calls))
    assert p.run(["build", "sft"], log=lambda m: None) == {"build": "done", "sft": "done"}
    assert (tmp_path / "run" / "dataset" / "COMPLETE").is_file() and (tmp_path / "run" / "sft" / "out.json").is_file()
    assert (tmp_path / "run" / "config.yaml").is_file()
    p2 = Pipeline(tmp_path / "run", _config(), make_stages(calls))
    assert p2.run(["build", "sft", "pairs"], log=lambda m: None) == {"build": "skipped", "sft": "skipped",
                                                                      "pairs": "done"}
    assert calls == ["build", "sft", "pairs"]


def test_a_crash_leaves_no_final_dir_and_rerun_resumes_in_the_partial_dir(tmp_path):
    calls, fail = [], {"sft": 1}
    run = tmp_path / "run"
    with pytest.raises(Boom):
        Pipeline(run, _config(), make_stages(calls, fail)).run(["build", "sft"], log=lambda m: None)
    assert (run / "dataset" / "COMPLETE").is_file()
    assert not (run / "sft").exists()  # never a half-finished final directory
    assert (run / ".partial" / "sft" / "part.txt").is_file()  # the work is kept for resuming

    seen = {}

    def sft(ctx):
        seen["leftover"] = (ctx.work / "part.txt").read_text()
        (ctx.work / "out.json").write_text("{}")

    stages = make_stages(calls)
    stages["sft"] = sft
    assert Pipeline(run, _config(), stages).run(["build", "sft"], log=lambda m: None) == \
        {"build": "skipped", "sft": "done"}
    assert seen["leftover"] == "partial" and (run / "sft" / "COMPLETE").is_file()
    assert not (run / ".partial").exists()


def test_another_config_in_the_same_run_dir_is_an_error(tmp_path):
    Pipeline(tmp_path, _config(), make_stages([])).run(["build"], log=lambda m: None)
    with pytest.raises(UserError, match="sft.lr_llm"):
        Pipeline(tmp_path, _config(sft={"lr_llm": 0.5}), make_stages([])).run(["sft"], log=lambda m: None)


def test_parse_stages():
    assert parse_stages(None) == ["build", "sft", "pairs", "tpo", "eval"]
    assert parse_stages("eval, sft") == ["sft", "eval"]
    with pytest.raises(UserError, match="'dpo'"):
        parse_stages("sft,dpo")


def test_digests_ignore_watch_only_keys_and_fields_at_their_default():
    from llavida_core.training.pipeline import _without_defaults, config_digest

    base = resolve(overrides={"backbone": "qwen25vl", "preset": "test"})
    logged = resolve(overrides={"backbone": "qwen25vl", "preset": "test", "sft": {"report_to": ["tensorboard"]}})
    other = resolve(overrides={"backbone": "qwen25vl", "preset": "test", "sft": {"lr_llm": 1e-2}})
    assert config_digest(base, "sft") == config_digest(logged, "sft")
    assert config_digest(base, "sft") != config_digest(other, "sft")
    # A field at its default value is left out, so a key added in a later version at its default keeps
    # the digests of stages written before it existed.
    assert _without_defaults({"a": 1, "b": {"c": 2, "d": 3}, "e": 5}, {"a": 1, "b": {"c": 2, "d": 4}}) == \
        {"b": {"d": 3}, "e": 5}


def test_spread_subset_takes_samples_over_the_whole_split(tmp_path):
    from llavida_core.training.pipeline import Context
    from llavida_core.training.stages import Runtime

    class Split:
        def has_split(self, split):
            return True

    from llavida_core.plugins import load_registry

    rt = Runtime(Context(config=resolve(overrides={"backbone": "qwen25vl", "preset": "test"}), run_dir=tmp_path),
                 load_registry())
    rt._dataset = Split()
    rt._samples[("val", False)] = list(range(100))
    assert rt.samples("val", 4) == [0, 1, 2, 3]
    assert rt.samples("val", 4, subset="spread") == [0, 25, 50, 75]
    assert rt.samples("val", 200, subset="spread") == list(range(100))
