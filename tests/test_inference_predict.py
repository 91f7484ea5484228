"""`llavida predict`: rows that `llavida evaluate` reads, cache on/off and batching agree, option checks."""

from __future__ import annotations

import json

import pytest
from data_fixtures import run_cli

_MEMO: dict = {}


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    """A schema_first, six-view synthetic dataset with small images (two scenes)."""
    if "ds" not in _MEMO:
        from llavida_core.data.builder import build_dataset
        from llavida_core.data.options import BuildOptions
        from llavida_core.data.synth import synthesize

        tmp = tmp_path_factory.mktemp("predict")
        synthesize(tmp / "nus", scenes=2, seed=0, image_size=(160, 90))
        build_dataset(tmp / "nus", "v1.0-mini", tmp / "DS", options=BuildOptions(prompt={"layout": "schema_first"}),
                      progress=False)
        _MEMO["ds"] = tmp / "DS"
    return _MEMO["ds"]


def tokens(ds, n=2) -> list[str]:
    from llavida_core.data.dataset import load_dataset

    return [r["sample_token"] for r in load_dataset(ds).records("val")[:n]]


@pytest.fixture(scope="module")
def system_ds(tmp_path_factory):
    """The same scenes with the ``system`` layout and the front view."""
    from llavida_core.data.builder import build_dataset
    from llavida_core.data.options import BuildOptions
    from llavida_core.data.synth import synthesize

    tmp = tmp_path_factory.mktemp("predict-system")
    synthesize(tmp / "nus", scenes=2, seed=0, image_size=(160, 90))
    build_dataset(tmp / "nus", "v1.0-mini", tmp / "DS", options=BuildOptions(prompt={"layout": "system", "views": "front"}),
                  progress=False)
    return tmp / "DS"


def predict(ds, out, *extra, backbone="qwen25vl") -> list[dict]:
    argv = ["predict", "--backbone", backbone, "--preset", "test", "--dataset", str(ds), "--split", "val",
            "--tokens", ",".join(tokens(ds)), "--max-new-tokens", "6", "--device", "cpu", "--output", str(out),
            *extra]
    assert run_cli(argv) == 0
    return [json.loads(line) for line in out.read_text().splitlines()]


def test_rows_and_evaluate_reads_them(ds, tmp_path):
    from llavida_core.evaluation.loaders import load_predictions

    rows = predict(ds, tmp_path / "a.jsonl", "--mode", "direct")
    assert [r["token"] for r in rows] == tokens(ds)
    for r in rows:
        assert set(r) == {"token", "text", "trajectory", "meta_actions", "prefill_ms", "rollout_ms", "output_tokens"}
        assert r["text"].startswith("### Correct action:")  # the direct trigger is part of the answer
        assert 1 <= r["output_tokens"] <= 6
        assert r["prefill_ms"] > 0 and r["rollout_ms"] >= 0
        assert r["trajectory"] is None and r["meta_actions"] is None  # an untrained model's answer
    assert set(load_predictions(tmp_path / "a.jsonl")) == set(tokens(ds))


def test_kv_cache_and_batching_do_not_change_answers_float64(ds, tmp_path):
    base = predict(ds, tmp_path / "c.jsonl", "--dtype", "float64", "--kv-cache")
    nocache = predict(ds, tmp_path / "n.jsonl", "--dtype", "float64", "--no-kv-cache")
    batched = predict(ds, tmp_path / "b.jsonl", "--dtype", "float64", "--batch-size", "2")
    texts = [r["text"] for r in base]
    assert [r["text"] for r in nocache] == texts == [r["text"] for r in batched]
    assert batched[0]["prefill_ms"] == batched[1]["prefill_ms"]  # a batch's time, divided evenly


def test_system_layout_predicts_the_same_with_and_without_the_cache_on_llava_next(system_ds, tmp_path):
    run = {"backbone": "llava_next"}
    base = predict(system_ds, tmp_path / "c.jsonl", "--dtype", "float64", "--kv-cache", **run)
    nocache = predict(system_ds, tmp_path / "n.jsonl", "--dtype", "float64", "--no-kv-cache", **run)
    batched = predict(system_ds, tmp_path / "b.jsonl", "--dtype", "float64", "--batch-size", "2", **run)
    assert [r["text"] for r in nocache] == [r["text"] for r in base] == [r["text"] for r in batched]
    assert all(r["output_tokens"] >= 1 for r in base)


def test_no_timings_reruns_are_byte_identical(ds, tmp_path):
    a = predict(ds, tmp_path / "1.jsonl", "--no-timings")
    predict(ds, tmp_path / "2.jsonl", "--no-timings")
    assert (tmp_path / "1.jsonl").read_bytes() == (tmp_path / "2.jsonl").read_bytes()
    assert a[0]["prefill_ms"] is None


def test_row_of_a_parsed_answer():
    from llavida_core.answer import format_answer
    from llavida_core.inference.predict import _row

    traj = [[0.0, 1.5 * i] for i in range(1, 7)]
    text = format_answer(traj, [("STRAIGHT", "MAINTAIN")] * 3, direct=True)
    row = _row("t", text, 1.0, 2.0, 30)
    assert row["trajectory"] == traj and row["meta_actions"] == [["STRAIGHT", "MAINTAIN"]] * 3


def test_training_options_mismatch_exits_2(ds, tmp_path, capsys):
    from llavida_core.io import write_json

    model = tmp_path / "model"
    model.mkdir()
    write_json(model / "llavida_training.json", {"backbone": "qwen25vl", "stage": "sft",
                                                 "data_options": {"layout": "paper", "views": "all"}})
    code = run_cli(["predict", "--backbone", "qwen25vl", "--model", str(model), "--dataset", str(ds),
                    "--output", str(tmp_path / "x.jsonl")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "layout" in err[0] and "schema_first" in err[0]
    assert not (tmp_path / "x.jsonl").exists()


@pytest.mark.parametrize("extra,needle", [
    (["--tokens", "nope"], "--tokens"),
    (["--mode", "fast"], "--mode"),
    (["--batch-size", "0"], "--batch-size"),
])
def test_bad_input_exits_2(ds, tmp_path, capsys, extra, needle):
    code = run_cli(["predict", "--backbone", "qwen25vl", "--preset", "test", "--dataset", str(ds),
                    "--output", str(tmp_path / "x.jsonl"), *extra])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and needle in err[0]


@pytest.mark.parametrize("backbone", ["qwen25vl", "llava_next"])
def test_a_bad_backbone_option_is_the_same_line_in_predict_and_train(ds, tmp_path, capsys, backbone):
    """predict parses its backbone options through the registry, as train parses ``backbone_options``."""
    code = run_cli(["predict", "--backbone", backbone, "--preset", "test", "--dataset", str(ds),
                    "--dtype", "int8", "--device", "cpu", "--output", str(tmp_path / "x.jsonl")])
    predicted = capsys.readouterr().err
    (tmp_path / "run.yaml").write_text("backbone_options:\n  dtype: int8\n")
    trained = run_cli(["train", "--backbone", backbone, "--preset", "test", "--config", str(tmp_path / "run.yaml"),
                       "--output", str(tmp_path / "run")])
    assert code == trained == 2 and predicted == capsys.readouterr().err
    assert predicted.count("\n") == 1 and f"backbone {backbone} option dtype" in predicted, predicted
    assert "'int8' is not one of float32" in predicted
    assert not (tmp_path / "x.jsonl").exists() and not (tmp_path / "run").exists()


def test_missing_dataset_exits_2(tmp_path, capsys):
    code = run_cli(["predict", "--backbone", "qwen25vl", "--preset", "test", "--dataset", str(tmp_path / "none"),
                    "--output", str(tmp_path / "x.jsonl")])
    assert code == 2 and "dataset not found" in capsys.readouterr().err


@pytest.mark.parametrize("key,trained,data", [
    ("layout", "system", "paper"),
    ("views", "front", "all"),
    ("variant", "paper_verbatim", "default"),
    ("ablations", {"ego": False}, {}),
    ("history_format", "cm_steps", "waypoints"),
    ("instruction", "brief", "paper"),
    ("object_history", True, False),
    ("answer_format", "compact", "canonical"),
])
def test_every_prompt_option_a_model_saw_must_match(tmp_path, key, trained, data):
    from llavida_core.data.options import MATCHED, BuildOptions
    from llavida_core.errors import UserError
    from llavida_core.io import write_json
    from llavida_core.modelio.saved import check_options

    assert key in MATCHED
    saw = BuildOptions(prompt={key: trained}, direct_ratio=1.0)
    write_json(tmp_path / "llavida_training.json", {"backbone": "qwen25vl", "stage": "sft",
                                                    "data_options": saw.model_dump(mode="json")})
    check_options(tmp_path, saw.model_copy(update={"direct_ratio": 0.0, "max_objects": 3}))  # not prompt options
    with pytest.raises(UserError, match=f"prompt.{key}="):
        check_options(tmp_path, BuildOptions(prompt={key: data}))
    # a version-1 record: the prompt options flat, variant spelled prompt_variant
    flat = {"prompt_variant" if key == "variant" else key: trained, "perception": "gt", "perception_details": None}
    write_json(tmp_path / "llavida_training.json", {"backbone": "qwen25vl", "stage": "sft", "data_options": flat})
    check_options(tmp_path, saw)
    with pytest.raises(UserError, match=f"prompt.{key}="):
        check_options(tmp_path, BuildOptions(prompt={key: data}))
