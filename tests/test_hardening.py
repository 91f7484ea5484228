"""Hostile input at the config, JSON and prediction boundaries, and a diverging training step: one line, exit 2."""


import numpy as np
import pytest
import torch

from llavida_core.cli import main
from llavida_core.errors import UserError
from llavida_core.io import read_json, read_jsonl, write_json, write_jsonl


def _train(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["train", "--backbone", "qwen25vl", "--preset", "test", *argv])
    return exc.value.code, capsys.readouterr().err


@pytest.mark.parametrize("text, needle", [
    ("sft:\n  lr_llm: .inf\n", "sft.lr_llm"),
    ("tpo:\n  beta: .nan\n", "tpo.beta"),
    ("sft:\n  lr_scheduler: cosinus\n", "sft.lr_scheduler"),
    ("a: &a [1, 2]\nb: &b [*a, *a]\ndata:\n  options: {x: [*b, *b]}\n", "YAML aliases"),
])
def test_bad_config_values_are_refused_before_anything_is_written(text, needle, tmp_path, capsys):
    config = tmp_path / "run.yaml"
    config.write_text(text)
    code, err = _train(["--config", str(config), "--output", str(tmp_path / "run")], capsys)
    assert code == 2 and needle in err and err.strip().count("\n") == 0, err
    assert not (tmp_path / "run").exists()


def test_a_config_that_is_not_utf8_is_one_line(tmp_path, capsys):
    config = tmp_path / "run.yaml"
    config.write_bytes(b"sft:\n  lr_llm: 1\xff\n")
    code, err = _train(["--config", str(config), "--output", str(tmp_path / "run")], capsys)
    assert code == 2 and "not UTF-8" in err


def test_json_readers_refuse_duplicate_keys_nan_and_bad_utf8(tmp_path):
    (tmp_path / "a.json").write_text('{"t1": [[0, 1]], "t1": [[0, 2]]}')
    with pytest.raises(UserError, match="'t1' appears twice"):
        read_json(tmp_path / "a.json")
    (tmp_path / "b.jsonl").write_text('{"token": "t", "trajectory": NaN}\n')
    with pytest.raises(UserError, match=r"b\.jsonl:1: .*NaN is not a JSON number"):
        read_jsonl(tmp_path / "b.jsonl")
    (tmp_path / "c.jsonl").write_bytes(b'{"token": "\xff"}\n')
    with pytest.raises(UserError, match="not UTF-8"):
        read_jsonl(tmp_path / "c.jsonl")


def test_writers_refuse_non_finite_numbers(tmp_path):
    with pytest.raises(ValueError, match="non-finite"):
        write_json(tmp_path / "x.json", {"l2": float("inf")})
    with pytest.raises(ValueError, match="non-finite"):
        write_jsonl(tmp_path / "x.jsonl", [{"l2": float("nan")}])
    assert not (tmp_path / "x.json").exists() and not (tmp_path / "x.jsonl").exists()


@pytest.mark.parametrize("value, needle", [
    ([["0.1", "1.0"]] * 6, "strings, booleans or another shape"),
    ([[True, 1.0]] * 6, "strings, booleans or another shape"),
    (np.array([[0, 1]] * 6, dtype=bool), "strings, booleans or another shape"),
    ([[0.0, 1e308]] * 6, "beyond"),
    ([[0.0, float("inf")]] * 6, "non-finite"),
])
def test_predictions_must_be_plain_finite_numbers(value, needle):
    from llavida_core.evaluation.loaders import coerce_prediction

    with pytest.raises(UserError, match=needle):
        coerce_prediction("tok", value)
    traj, _, _ = coerce_prediction("tok", [[0, 1.5]] * 6)
    assert traj.shape == (6, 2)


def test_a_non_finite_loss_stops_training_with_one_line(tmp_path):
    from transformers import Qwen2Config, Qwen2ForCausalLM

    from llavida_core.backbone import ModuleKeys
    from llavida_core.config import SFTConfig
    from llavida_core.training.loss import span_weights
    from llavida_core.training.trainers import WeightedSFTTrainer, training_arguments

    model = Qwen2ForCausalLM(Qwen2Config(vocab_size=40, hidden_size=16, intermediate_size=32, num_hidden_layers=1,
                                         num_attention_heads=2, num_key_value_heads=1))
    with torch.no_grad():
        model.lm_head.weight[0, 0] = float("nan")  # as after a diverged update
    ids = torch.arange(1, 11)[None]
    spans = torch.tensor([[0, 0, 0, 4, 4, 4, 3, 3, 1, 1]])
    labels = torch.where(spans == 0, -100, ids)
    item = {"input_ids": ids, "attention_mask": torch.ones_like(ids), "labels": labels, "span_ids": spans,
            "loss_weights": span_weights(spans, labels, 1.2)}
    keys = ModuleKeys(vision=("none.",), projector=("none.",), language=("model.", "lm_head"))
    conf = SFTConfig(max_steps=1, per_device_batch=1, global_batch=1, lr_llm=1e-3, lr_vision=1e-3)
    trainer = WeightedSFTTrainer(model=model, train_dataset=[item], data_collator=lambda items: items[0],
                                 module_keys=keys, args=training_arguments(conf, tmp_path, seed=0, disable_tqdm=True))
    with pytest.raises(UserError, match=r"SFT step 1: the loss is nan \(not finite\)"):
        trainer.train()


def test_pickle_bombs_are_resolved_once_and_cycles_refused(tmp_path):
    import pickle

    from llavida_core.evaluation.safe_pickle import safe_load

    level = [np.zeros(2)]
    for _ in range(30):  # 10^30 leaves as a tree; 31 lists with memo-shared items as pickled
        level = [level] * 10
    (tmp_path / "bomb.pkl").write_bytes(pickle.dumps({"tok": level}, protocol=4))
    assert (tmp_path / "bomb.pkl").stat().st_size < 2000
    obj = safe_load(tmp_path / "bomb.pkl")
    assert obj["tok"][0] is obj["tok"][9]  # shared as in the file, not copied into a tree
    selfref: list = []
    selfref.append(selfref)
    (tmp_path / "self.pkl").write_bytes(pickle.dumps({"tok": selfref}))
    with pytest.raises(UserError, match="contains itself"):
        safe_load(tmp_path / "self.pkl")
    deep: list = [1]
    for _ in range(40):
        deep = [deep]
    (tmp_path / "deep.pkl").write_bytes(pickle.dumps(deep))
    with pytest.raises(UserError, match="nested deeper than 32"):
        safe_load(tmp_path / "deep.pkl")
    # Through the prediction loader, the shared structure is refused by its shape without being walked.
    from llavida_core.evaluation.loaders import coerce_prediction, load_predictions

    with pytest.raises(UserError, match="not a numeric"):
        coerce_prediction("tok", load_predictions(tmp_path / "bomb.pkl")["tok"])


def test_a_second_writer_of_a_run_or_dataset_directory_is_refused(tmp_path, capsys):
    from llavida_core.io import exclusive_lock

    run = tmp_path / "run"
    with exclusive_lock(run / ".lock", "run directory"):  # as a running `llavida train` holds it
        code, err = _train(["--output", str(run)], capsys)
    assert code == 2 and "is being written by pid" in err and err.strip().count("\n") == 0
    assert not (run / "config.yaml").exists()
    with exclusive_lock(tmp_path / ".DS.lock", "dataset directory"):
        with pytest.raises(SystemExit) as exc:
            main(["build-dataset", "--dataroot", str(tmp_path), "--version", "v1.0-mini",
                  "--output", str(tmp_path / "DS")])
    assert exc.value.code == 2 and "dataset directory" in capsys.readouterr().err
    (tmp_path / "file").write_text("x")
    code, err = _train(["--output", str(tmp_path / "file")], capsys)
    assert code == 2 and "is a file, not a run directory" in err


def test_front_only_rendering_needs_front_view_prompts(tmp_path, capsys):
    config = tmp_path / "run.yaml"
    config.write_text("data:\n  synthetic:\n    render: front\n  options:\n    prompt:\n      views: all\n")
    code, err = _train(["--config", str(config), "--output", str(tmp_path / "run")], capsys)
    assert code == 2 and "render front draws only CAM_FRONT" in err


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_number = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.sampled_from(["1e999", "-1e400", "1e5",
                                                                                                "100001", "nan"]))


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(_number, _number), min_size=6, max_size=6), st.text(max_size=40))
def test_a_parsed_trajectory_is_always_finite_and_bounded(points, noise):
    from llavida_core.answer import MAX_COORD_M, parse_answer

    text = noise + "### 3-second trajectory: [" + ", ".join(f"({x}, {y})" for x, y in points) + "]"
    parsed = parse_answer(text)
    if parsed.trajectory is not None:
        assert parsed.trajectory.shape == (6, 2) and np.isfinite(parsed.trajectory).all()
        assert np.abs(parsed.trajectory).max() <= MAX_COORD_M
    else:
        assert parsed.reason


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=300))
def test_the_restricted_unpickler_fails_only_with_one_line(tmp_path_factory, data):
    import pickle

    from llavida_core.evaluation.safe_pickle import safe_load

    path = tmp_path_factory.mktemp("p") / "x.pkl"
    for payload in (data, pickle.PROTO + bytes([4]) + data):  # raw bytes, and bytes after a valid header
        path.write_bytes(payload)
        try:
            safe_load(path)
        except UserError as err:
            assert "\n" not in str(err)


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=200))
def test_the_json_readers_fail_only_with_one_line(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("j") / "x.json"
    path.write_bytes(data)
    for reader in (read_json, read_jsonl):
        try:
            reader(path)
        except UserError as err:
            assert "\n" not in str(err)
