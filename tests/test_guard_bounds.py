"""Options that make no sense are refused with the config, and big inputs cost what they must.

The schema walk: every numeric field of the run config (nested models, optional numbers, tuple items, lists of
models, dicts of numbers), of every registered backbone's options, of the tiler and of every perception
provider's options is refused at -1e30 and +1e30 (and the integer ones at -2**62 and 2**62) *by its own
bound*, so a field added without one fails here. The shipped configs still pass. Big inputs: a 10**6-key
config, nesting 10**5 deep (YAML, JSON, detections), predictions for 10**6 tokens the GT lacks, absurd
``--max-new-tokens`` / ``--batch-size`` / ``--samples``: a refusal in milliseconds, or bounded memory.
"""

from __future__ import annotations

import json
import types
import typing
from pathlib import Path

import pytest
from data_fixtures import run_cli
from pydantic import BaseModel, ValidationError

from llavida_core.config import PROFILES, RunConfig, export_profile, load_yaml, parse_sets, resolve
from llavida_core.errors import UserError
from llavida_core.plugins import load_registry

ROOT = Path(__file__).resolve().parent.parent
BOUND_ERRORS = {"greater_than", "greater_than_equal", "less_than", "less_than_equal"}


# ---------------------------------------------------------------- the schema walk
def _unwrap(annotation):
    """``Annotated[X, ...]`` -> X; ``X | None`` -> X (None when the union has several other members)."""
    while typing.get_origin(annotation) is typing.Annotated:
        annotation = typing.get_args(annotation)[0]
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        members = [a for a in typing.get_args(annotation) if a is not type(None)]
        return _unwrap(members[0]) if len(members) == 1 else None
    return annotation


def _is_model(annotation) -> bool:
    return isinstance(annotation, type) and issubclass(annotation, BaseModel)


def numeric_leaves(model: type[BaseModel], prefix: tuple = ()):
    """``(path, int | float)`` of every number a ``model`` document can hold (list items and dict values at
    index 0 / their first default key)."""
    for name, info in model.model_fields.items():
        yield from _leaves(_unwrap(info.annotation), (*prefix, name), info.get_default(call_default_factory=True))


def _leaves(annotation, path: tuple, default):
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if annotation in (int, float):
        yield path, annotation
    elif _is_model(annotation):
        yield from numeric_leaves(annotation, path)
    elif origin is tuple:
        for i, item in enumerate(args):
            yield from _leaves(_unwrap(item), (*path, i), None)
    elif origin is list and args:
        yield from _leaves(_unwrap(args[0]), (*path, 0), None)
    elif origin is dict and args:
        key = next(iter(default)) if isinstance(default, dict) and default else "x"
        yield from _leaves(_unwrap(args[1]), (*path, key), None)


def _document(model: type[BaseModel], path: tuple, value):
    """The smallest document of ``model`` holding ``value`` at ``path`` (required text fields filled in)."""
    doc = {n: "x" for n, info in model.model_fields.items() if info.is_required() and info.annotation is str}
    head, rest = path[0], path[1:]
    if not rest:
        doc[head] = value
        return doc
    info = model.model_fields[head]
    doc[head] = _inner(_unwrap(info.annotation), rest, value, info.get_default(call_default_factory=True))
    return doc


def _inner(annotation, path: tuple, value, default):
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if _is_model(annotation):
        return _document(annotation, path, value)
    head, rest = path[0], path[1:]
    if origin is tuple:
        items = list(default) if default is not None else [1] * len(args)
        items[head] = _inner(_unwrap(args[head]), rest, value, None) if rest else value
        return items
    item_type = _unwrap(args[0] if origin is list else args[1])
    item = _inner(item_type, rest, value, None) if rest else value
    return [item] if origin is list else {head: item}


def _schemas():
    """The models whose numbers a run config or a CLI option reaches, with a label."""
    import fourth_backbone

    from llavida_core.tiler import Tiler

    registry = load_registry(extra_plugins=[(fourth_backbone, "fourth")])
    out = {"RunConfig": RunConfig, "Tiler": Tiler}
    for name in registry.names("backbone"):
        out[f"backbone {name} options"] = registry.backbone(name).options
    for name in registry.names("perception"):
        out[f"perception {name} options"] = registry.get("perception", name).options
    for name in registry.names("reward"):
        out[f"reward {name} options"] = registry.get("reward", name).options
    for name in registry.names("labeler"):
        out[f"labeler {name} options"] = registry.get("labeler", name).options
    return out


LEAVES = [(label, model, path, kind) for label, model in _schemas().items()
          for path, kind in numeric_leaves(model)]


def test_the_walk_sees_the_fields_it_must():
    seen = {(label, ".".join(map(str, path))) for label, _, path, _ in LEAVES}
    for expected in [("RunConfig", "seed"), ("RunConfig", "sft.lr_llm"), ("RunConfig", "data.options.max_objects"),
                     ("RunConfig", "data.synthetic.image_size.1"), ("RunConfig", "rewards.0.weight"),
                     ("RunConfig", "data.options.thresholds.turn_min_deg"),
                     ("RunConfig", "data.options.openai.timeout_s"),
                     ("RunConfig", "eval.max_new_tokens"), ("RunConfig", "grpo.group_size"), ("Tiler", "grid.0"),
                     ("backbone qwen25vl options", "min_pixels"), ("backbone qwen2vl_fourth options", "view_pixels"),
                     ("perception bevformer options", "gates_m.car"), ("labeler rule options", "turn_min_deg")]:
        assert expected in seen, expected
    assert len(LEAVES) > 90


@pytest.mark.parametrize("label, model, path, kind", LEAVES,
                         ids=[f"{label}:{'.'.join(map(str, path))}" for label, _, path, _ in LEAVES])
def test_every_numeric_field_has_both_bounds(label, model, path, kind):
    big = 2**62 if kind is int else 1e30
    for value in (-big, big):
        with pytest.raises(ValidationError) as err:
            model.model_validate(_document(model, path, value))
        first = err.value.errors()[0]
        assert tuple(first["loc"]) == path and first["type"] in BOUND_ERRORS, (value, first)


def test_the_shipped_configs_and_every_backbones_defaults_pass():
    for name in PROFILES:
        cfg = resolve(profile=name)
        assert resolve(file=None, overrides=cfg.to_dict()) == cfg
    demo = load_yaml(ROOT / "configs" / "demo.yaml")
    assert resolve(file=ROOT / "configs" / "demo.yaml") == resolve(profile="demo") and demo["profile"] == "demo"
    assert export_profile("demo") == (ROOT / "configs" / "demo.yaml").read_text()
    for label, model in _schemas().items():
        required = {"Tiler": {"name": "x"}, "labeler model options": {"path": "x"}}
        model.model_validate(required.get(label, {}))


# ---------------------------------------------------------------- refused with the config, before any write
def _train(argv, capsys):
    code = run_cli(["train", "--backbone", "qwen25vl", "--preset", "test", *argv])
    return code, capsys.readouterr().err


@pytest.mark.parametrize("text, needle", [
    ("data:\n  options:\n    max_objects: -1\n", "data.options.max_objects"),
    ("seed: 4294967296\n", "seed"),  # numpy's seeding takes 0 .. 2**32 - 1
    ("seed: -1\n", "seed"),
    ("sft:\n  per_device_batch: 0\n", "sft.per_device_batch"),
    ("eval:\n  max_new_tokens: 1000000000\n", "eval.max_new_tokens"),
    ("tpo:\n  k: 100000\n", "tpo.k"),
    ("data:\n  synthetic:\n    image_size: [0, 36]\n", "data.synthetic.image_size.0"),
    ("data:\n  options:\n    thresholds:\n      turn_min_deg: 720\n", "data.options.thresholds.turn_min_deg"),
    ("rewards:\n  - {name: l2, weight: 1.0e+300}\n", "rewards.0.weight"),
    ("backbone_options:\n  view_pixels: 0\n", "view_pixels"),
    ("backbone_options:\n  min_pixels: -3136\n", "min_pixels"),
    ("backbone_options:\n  tiler: identity\n  view_pixels: 28\n  min_pixels: 4000\n", "below min_pixels"),
])
def test_options_that_make_no_sense_are_refused_before_anything_is_written(text, needle, tmp_path, capsys):
    (tmp_path / "run.yaml").write_text(text)
    code, err = _train(["--config", str(tmp_path / "run.yaml"), "--output", str(tmp_path / "run")], capsys)
    assert code == 2 and needle in err and err.count("\n") == 1, err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("stages", ["", ",", " , "])
def test_an_empty_stage_list_is_refused(stages, tmp_path, capsys):
    code, err = _train(["--stages", stages, "--output", str(tmp_path / "run")], capsys)
    assert code == 2 and "--stages: give at least one stage" in err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("argv, needle", [
    (["predict", "--max-new-tokens", "1000000000"], "--max-new-tokens must be in 1..32768"),
    (["predict", "--batch-size", "1000000000"], "--batch-size must be in 1..4096"),
    (["predict", "--batch-size", "0"], "--batch-size must be in 1..4096"),
    (["bench", "latency", "--samples", "1000000000"], "--samples must be in 1.."),
    (["bench", "latency", "--repeats", "1000000000"], "--repeats must be in 1..1000"),
    (["bench", "latency", "--scenes", "100000"], "--scenes must be in 1..1000"),
    (["bench", "sampling", "--k", "1000000"], "--k must be in 1..1024"),
    (["bench", "sampling", "--new-tokens", "1000000000"], "--new-tokens must be in 1..32768"),
    (["bench", "evaluator", "--samples", "1000000000"], "--samples must be in 1..50000"),
    (["bench", "evaluator", "--seed", "-1"], "--seed must be in 0..4294967295"),
])
def test_absurd_command_line_values_are_refused_at_once(argv, needle, tmp_path, capsys):
    if argv[0] == "predict":
        argv = [*argv, "--backbone", "qwen25vl", "--preset", "test", "--dataset", str(tmp_path / "DS"),
                "--output", str(tmp_path / "a.jsonl")]
    elif argv[1] != "evaluator":
        argv = [*argv, "--backbone", "qwen25vl", "--preset", "test"]
    assert run_cli(argv) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1, err


# ---------------------------------------------------------------- big inputs
def test_a_config_with_a_million_keys_is_refused_before_it_is_parsed(tmp_path):
    path = tmp_path / "run.yaml"
    with open(path, "w") as f:
        f.writelines(f"k{i:07d}: 1\n" for i in range(10**6))  # 12 MB: minutes in the YAML parser
    with pytest.raises(UserError, match=r"run\.yaml: 12000000 bytes; a run config is at most 262144 bytes"):
        load_yaml(path)


@pytest.mark.parametrize("text", ["a: " + "[" * 10**5 + "]" * 10**5 + "\n",
                                  "".join("  " * i + "- \n" for i in range(200)),
                                  "a: " + "{b: " * 33 + "1" + "}" * 33 + "\n"])
def test_deep_yaml_is_one_line(text, tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text(text)
    with pytest.raises(UserError, match=r"run\.yaml: (nested deeper than 32 levels|not valid YAML)"):
        load_yaml(path)


def test_a_deep_set_value_is_refused_and_shown_short():
    with pytest.raises(UserError) as err:
        parse_sets(["data.options.x=" + "[" * 100 + "]" * 100])
    assert "nested deeper than 32" in str(err.value) and len(str(err.value)) < 200
    # beyond libyaml's own limit the value is not YAML, hence text (as any non-YAML value), which the
    # config's validation then refuses: no recursion either way
    assert parse_sets(["x=" + "[" * 10**5])["x"] == "[" * 10**5
    assert parse_sets(["a.b=[[1, 2], {c: 3}]"]) == {"a": {"b": [[1, 2], {"c": 3}]}}


def test_deep_json_and_detections_are_one_line(tmp_path):
    from llavida_core.detections import load_submission
    from llavida_core.io import read_json

    deep = "[" * 10**6 + "]" * 10**6
    (tmp_path / "deep.json").write_text(deep)
    (tmp_path / "results_nusc.json").write_text('{"meta": {}, "results": {"t": ' + deep + "}}")
    with pytest.raises(UserError, match=r"deep\.json: not valid JSON \(nested too deeply\)"):
        read_json(tmp_path / "deep.json")
    with pytest.raises(UserError, match=r"results_nusc\.json: not valid JSON \(nested too deeply\)"):
        load_submission(tmp_path / "results_nusc.json")


def _predictions_file(path: Path, n_extra: int, gt: list[str]) -> None:
    """A JSON object: ``n_extra`` trajectories for tokens outside ``gt``, then a raw answer for ``gt[0]`` and
    trajectories for the rest of ``gt``."""
    traj = json.dumps([[0.1 * i, 1.0 * i] for i in range(1, 7)])
    with open(path, "w") as f:
        f.write("{")
        f.writelines(f'"x{i:07d}": {traj}, ' for i in range(n_extra))
        f.write(f'"{gt[0]}": "no answer", ' + ", ".join(f'"{t}": {traj}' for t in gt[1:]) + "}")


def test_predictions_for_tokens_the_gt_lacks_are_counted_not_kept(tmp_path):
    import tracemalloc

    from llavida_core.evaluation.loaders import load_predictions

    gt = [f"gt{i}" for i in range(5)]
    path = tmp_path / "pred.json"
    _predictions_file(path, 5000, gt)  # traced allocation is slow: few entries, the same ratio
    tracemalloc.start()
    preds = load_predictions(path, gt)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert sorted(preds) == gt and preds.extra_tokens == 5000 and preds[gt[0]].trajectory is None
    # the text itself and little more (2x the file); a whole-document parse holds 10x, 1.4 GB for 10**6
    assert peak < 3 * path.stat().st_size, peak
    everything = load_predictions(path)
    assert len(everything) == 5005 and everything.extra_tokens == 0
    rows = tmp_path / "pred.jsonl"
    rows.write_text("".join(json.dumps({"token": f"x{i}", "trajectory": []}) + "\n" for i in range(1000))
                    + json.dumps({"token": "gt0", "text": "no answer"}) + "\n")
    preds = load_predictions(rows, gt)
    assert list(preds) == ["gt0"] and preds.extra_tokens == 1000 and preds["gt0"].trajectory is None


def test_the_streamed_object_reader_agrees_with_json(tmp_path):
    from llavida_core.io import iter_object, loads

    for text in ['{}', ' {"a": [1, {"b": null}], "c" : "x" }\n', '{"a":1,}', '{"a" 1}', '{"a":1 "b":2}',
                 '{"a":1}x', '{"a":NaN}', '{"a":{"b":1,"b":2}}', '{', '', '{1:2}', '[1, 2]']:
        try:
            expected = loads(text)
        except ValueError:
            expected = ValueError
        try:
            items = list(iter_object(text, "p.json"))
            got = items[0][1] if items and items[0][0] is None else dict(items)
        except UserError as err:
            assert str(err).startswith("p.json: not valid JSON (")
            got = ValueError
        assert got == expected, text
