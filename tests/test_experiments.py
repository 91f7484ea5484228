"""`llavida compare` / `llavida ablate` on the test preset: outputs, shared data, resume, tables, errors."""

import json
from pathlib import Path

import pytest

from llavida_core.cli import main
from llavida_core.evaluation.metrics import HORIZONS
from llavida_core.experiments import ABLATIONS, COMPONENTS, ablation_override, parse_ablations, parse_models
from llavida_core.experiments_report import ablation_markdown, compare_markdown

STAGE_DIRS = ("dataset", "sft", "pairs", "tpo", "eval")


def _cli(argv, capsys):
    try:
        main(argv)
        code = 0
    except SystemExit as exc:  # typer's standalone mode exits 0 on success
        code = exc.code or 0
    return code, capsys.readouterr().err


def _markers(out: Path) -> dict:
    return {str(p): p.stat().st_mtime_ns for p in sorted(out.rglob("COMPLETE"))} | \
        {str(p): p.stat().st_mtime_ns for p in sorted(out.rglob("measure.json"))}


def _table(md: str, first_cell: str) -> tuple[list[str], dict[str, list[str]]]:
    """The first markdown table whose header starts with ``first_cell``: header, {row name: cells}."""
    lines = md.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"| {first_cell} |"))
    rows = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip().strip("|").split("|")])
    return rows[0], {r[0]: r for r in rows[2:]}


@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare") / "exp"
    try:
        main(["compare", "--backbones", "qwen25vl,internvl", "--preset", "test", "--output", str(out),
              "--latency-samples", "2"])
    except SystemExit as exc:
        assert exc.code in (0, None)
    return out


@pytest.fixture(scope="module")
def ablated(tmp_path_factory):
    out = tmp_path_factory.mktemp("ablate") / "exp"
    # the brief instruction names no reasoning, and the test profile's answers are all direct: no_reasoning's
    # dataset is then full's, record for record
    brief = out.parent / "brief.yaml"
    brief.write_text("data:\n  options:\n    instruction: brief\n")
    try:
        main(["ablate", "--backbone", "qwen25vl", "--preset", "test", "--ablations", "no_ego,full,no_reasoning",
              "--stages", "build,sft,eval", "--output", str(out), "--latency-samples", "1", "--config", str(brief)])
    except SystemExit as exc:
        assert exc.code in (0, None)
    return out


# ---------------------------------------------------------------- compare
@pytest.mark.slow
def test_compare_objectives_puts_sft_tpo_and_grpo_of_one_sft_model_side_by_side(tmp_path, capsys):
    out = tmp_path / "exp"
    code, err = _cli(["compare", "--backbones", "qwen25vl", "--objectives", "grpo,tpo", "--preset", "test",
                      "--output", str(out), "--latency-samples", "1"], capsys)
    assert code == 0, err
    result = json.loads((out / "comparison.json").read_text())
    rows = result["backbones"]
    assert list(rows) == ["qwen25vl / SFT", "qwen25vl / SFT+TPO", "qwen25vl / SFT+GRPO"]
    assert [r["stage"] for r in rows.values()] == ["sft", "tpo", "grpo"]
    assert {r["run"] for r in rows.values()} == {"runs/qwen25vl"}  # one run: one SFT model for all three
    assert [sorted(r["train_s_by_stage"]) for r in rows.values()] == [["sft"], ["pairs", "sft", "tpo"],
                                                                       ["grpo", "sft"]]
    assert result["settings"]["objectives"] == ["tpo", "grpo"]
    assert sorted(p.name for p in (out / "runs" / "qwen25vl").glob("measure_*.json")) == [
        "measure_grpo.json", "measure_sft.json", "measure_tpo.json"]
    _, body = _table((out / "comparison.md").read_text(), "Backbone")
    assert body["qwen25vl / SFT+GRPO"][1] == "SFT+GRPO"


@pytest.mark.slow
def test_compare_writes_one_run_per_backbone_sharing_the_dataset(compared):
    from llavida_core.plugins import load_registry

    result = json.loads((compared / "comparison.json").read_text())
    assert list(result["backbones"]) == ["qwen25vl", "internvl"]
    assert (compared / "data" / "dataset" / "COMPLETE").is_file()
    registry = load_registry()
    for name, row in result["backbones"].items():
        run = compared / "runs" / name
        for sub in STAGE_DIRS:
            assert (run / sub / "COMPLETE").is_file(), (name, sub)
        assert (run / "dataset").is_symlink()
        assert (run / "dataset").resolve() == (compared / "data" / "dataset").resolve()
        assert row["run"] == f"runs/{name}"
        # the TPO stage ran, so its numbers are the row's: the evaluator's blocks, copied
        report = json.loads((run / "eval" / "report.json").read_text())
        assert row["stage"] == "tpo"
        assert row["stp3"] == report["stages"]["tpo"]["stp3"] and row["uniad"] == report["stages"]["tpo"]["uniad"]
        cov = report["stages"]["tpo"]["coverage"]
        assert row["coverage"]["unparsed"] == cov["unparsed"] and "unparsed_tokens" not in row["coverage"]
        # parameters: the trained model's, counted on the saved TPO model
        loaded = registry.backbone(name).load(str(run / "tpo" / "model"))
        assert row["parameters"] == sum(p.numel() for p in loaded.model.parameters()) > 0
        # train_s: this command's wall time of sft + pairs + tpo, kept in the run directory
        timings = json.loads((run / "timings.json").read_text())
        assert set(row["train_s_by_stage"]) == {"sft", "pairs", "tpo"}
        assert row["train_s"] == pytest.approx(sum(timings[s] for s in ("sft", "pairs", "tpo")), abs=0.02)
        assert timings["sft"] > 0
        lat = row["latency"]
        assert row["latency_ms"] == lat["median_ms"] > 0 and lat["samples"] == 2 and lat["mode"] == "full"
        assert lat["prefill_ms"] > 0 and lat["rollout_ms"] > 0
    assert result["backbones"]["qwen25vl"]["parameters"] != result["backbones"]["internvl"]["parameters"]
    assert result["settings"]["preset"] == "test" and result["settings"]["stages"][-1] == "eval"
    cv = result["baselines"]["constant-velocity"]
    assert cv["uniad"]["l2"]["avg"] > 0
    assert (compared / "comparison.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_compare_markdown_has_table4_rows_and_columns(compared):
    result = json.loads((compared / "comparison.json").read_text())
    md = (compared / "comparison.md").read_text()
    head, rows = _table(md, "Backbone")
    assert head[:3] == ["Backbone", "stage", "scored"]
    assert head[-3:] == ["parameters", "train (s)", "latency (ms)"]
    assert len(head) == 3 + 16 + 3
    assert set(rows) == {"qwen25vl", "internvl", "*constant-velocity* (baseline)"}
    q = rows["qwen25vl"]
    assert q[1] == "SFT+TPO" and q[head.index("parameters")] == f"{result['backbones']['qwen25vl']['parameters']:,}"
    cv = result["baselines"]["constant-velocity"]
    row = rows["*constant-velocity* (baseline)"]
    assert row[head.index("UniAD L2 avg")] == f"{cv['uniad']['l2']['avg']:.2f}"
    assert row[head.index("ST-P3 L2 3s")] == f"{cv['stp3']['l2']['3s']:.2f}"
    compact_head, compact = _table(md.split("## Paper layout")[1], "Backbone")
    assert compact_head == ["Backbone", "L2 (S/U) (m)", "CR (S/U) (%)"]
    assert compact["constant-velocity"][1] == f"{cv['stp3']['l2']['avg']:.2f}/{cv['uniad']['l2']['avg']:.2f}"


@pytest.mark.slow
def test_compare_rerun_trains_nothing_and_writes_the_same_json(compared, capsys):
    before_markers = _markers(compared)
    before_json = (compared / "comparison.json").read_bytes()
    before_md = (compared / "comparison.md").read_bytes()
    code, err = _cli(["compare", "--backbones", "qwen25vl,internvl", "--preset", "test", "--output", str(compared),
                      "--latency-samples", "2"], capsys)
    assert code == 0
    assert "running in" not in err
    assert err.count("every stage complete, nothing trained") == 2
    assert err.count("complete, skipped") == 1 + 2 * len(STAGE_DIRS)  # the shared build + each run's stages
    assert _markers(compared) == before_markers  # no stage and no measurement redone
    assert (compared / "comparison.json").read_bytes() == before_json
    assert (compared / "comparison.md").read_bytes() == before_md


# ---------------------------------------------------------------- ablate
def _user_text(dataset: Path) -> str:
    path = min((dataset / "records" / "train").glob("*.jsonl"))
    record = json.loads(path.read_text().splitlines()[0])
    return " ".join(c.get("text", "") for c in record["conversations"][0]["content"])


@pytest.mark.slow
def test_ablate_runs_each_ablation_on_its_own_dataset(ablated):
    result = json.loads((ablated / "ablation.json").read_text())
    assert result["backbone"] == "qwen25vl"
    assert list(result["ablations"]) == ["full", "no_ego", "no_reasoning"]  # Table 2's order, whatever given
    full, no_ego = result["ablations"]["full"], result["ablations"]["no_ego"]
    assert full["components"] == dict.fromkeys(COMPONENTS, True)
    assert no_ego["components"] == {**dict.fromkeys(COMPONENTS, True), "ego": False}
    # full shares the unablated dataset; no_ego shares only the synthetic nuScenes and builds its own
    assert (ablated / "runs" / "full" / "dataset").is_symlink()
    assert (ablated / "runs" / "no_ego" / "synthetic").is_symlink()
    assert not (ablated / "runs" / "no_ego" / "dataset").is_symlink()
    meta = json.loads((ablated / "runs" / "no_ego" / "dataset" / "metadata.json").read_text())
    assert meta["options"]["prompt"]["ablations"]["ego"] is False
    assert "state information of the ego-vehicle" in _user_text(ablated / "runs" / "full" / "dataset")
    assert "state information of the ego-vehicle" not in _user_text(ablated / "runs" / "no_ego" / "dataset")
    for name in ("full", "no_ego"):
        row, run = result["ablations"][name], ablated / "runs" / name
        assert not (run / "tpo").exists() and not (run / "pairs").exists()
        report = json.loads((run / "eval" / "report.json").read_text())
        assert row["stage"] == "sft" and row["stp3"] == report["stages"]["sft"]["stp3"]  # no TPO: SFT's numbers
        assert set(row["train_s_by_stage"]) == {"sft"} and row["train_s"] > 0
        assert row["parameters"] > 0 and row["latency"]["samples"] == 1
    head, rows = _table((ablated / "ablation.md").read_text(), "Ablation")
    assert head[1:6] == ["Ego", "Obj", "Motion", "Reas.", "Meta"] and head[6] == "stage"
    assert rows["no_ego"][1:6] == ["✗", "✓", "✓", "✓", "✓"] and rows["no_ego"][6] == "SFT"
    assert rows["full"][1:6] == ["✓"] * 5
    assert (ablated / "ablation.png").is_file()


@pytest.mark.slow
def test_an_ablation_with_the_same_data_as_full_is_not_trained(ablated):
    from llavida_core.experiments import data_digest

    result = json.loads((ablated / "ablation.json").read_text())
    full, twin = result["ablations"]["full"], result["ablations"]["no_reasoning"]
    run = ablated / "runs" / "no_reasoning"
    assert data_digest(run / "dataset") == data_digest(ablated / "runs" / "full" / "dataset")
    assert data_digest(run / "dataset") != data_digest(ablated / "runs" / "no_ego" / "dataset")
    assert not (run / "sft").exists() and not (run / "eval").exists()  # built, compared, not trained
    assert twin["same_data_as"] == "full" and twin["components"]["reasoning"] is False
    assert twin["stp3"] == full["stp3"] and twin["uniad"] == full["uniad"] and twin["train_s"] is None
    md = (ablated / "ablation.md").read_text()
    _, rows = _table(md, "Ablation")
    assert rows["no_reasoning (= full)"][1:6] == ["✓", "✓", "✓", "✗", "✓"]
    assert "no_reasoning = full: the same dataset record for record" in md
    assert "only changes the instruction text" not in md  # that note is for trained direct-only ablations


# ---------------------------------------------------------------- tables and parsing (fast)
def _block(base: float) -> dict:
    """An evaluator block whose every number is distinct, so a misplaced column shows."""
    keys = (*HORIZONS, "avg")
    return {"l2": {h: base + i for i, h in enumerate(keys)},
            "collision": {h: base + 10 + i for i, h in enumerate(keys)}, "num_samples": 5}


def _row(stage, stp3, uniad, **extra) -> dict:
    return {"stage": stage, "stp3": stp3, "uniad": uniad,
            "coverage": {"complete": False, "missing": 1, "unparsed": 2, "extra_tokens": 0, "scored": 5},
            "parameters": 1234567, "train_s": 12.345, "train_s_by_stage": {"sft": 12.345}, "latency_ms": 9.87,
            "latency": {"median_ms": 9.87, "samples": 3, "mode": "full", "device": "cpu"}, **extra}


def test_table_columns_follow_the_headers():
    result = {"backbones": {"a": _row("tpo", _block(100), _block(200)), "b": _row("sft", None, None)},
              "baselines": {}, "settings": {"profile": "test", "preset": "test", "seed": 0,
                                            "stages": ["build", "sft", "eval"], "eval_split": "val"}}
    head, rows = _table(compare_markdown(result), "Backbone")
    a = rows["a"]
    for p, title, base in (("stp3", "ST-P3", 100), ("uniad", "UniAD", 200)):
        for i, h in enumerate((*HORIZONS, "avg")):
            assert a[head.index(f"{title} L2 {h}")] == f"{base + i:.2f}"
            assert a[head.index(f"{title} Col. {h}")] == f"{base + 10 + i:.2f}"
    assert a[1:3] == ["SFT+TPO", "5/8"] and a[-3:] == ["1,234,567", "12.3", "9.9"]
    assert rows["b"][1] == "SFT" and rows["b"][3:19] == ["—"] * 16


def test_ablation_table_marks_the_removed_component():
    comps = {**dict.fromkeys(COMPONENTS, True), "meta_action": False}
    result = {"backbone": "x", "ablations": {"no_meta_action": _row("tpo", _block(1), _block(2), components=comps)},
              "baselines": {}, "settings": {"profile": "demo", "preset": "tiny", "seed": 0,
                                            "stages": ["build"], "eval_split": "val"}}
    md = ablation_markdown(result, notes=["hello note"])
    _head, rows = _table(md, "Ablation")
    assert rows["no_meta_action"][1:6] == ["✓", "✓", "✓", "✓", "✗"]
    compact_head, compact = _table(md.split("## Paper layout")[1], "Ego")
    assert compact_head[5:] == ["L2 UniAD (m)", "L2 ST-P3 (m)", "Col. UniAD (%)", "Col. ST-P3 (%)"]  # Table 2's order
    assert next(iter(compact.values()))[5:] == ["5.00", "4.00", "15.00", "14.00"]
    assert "Note: hello note" in md


def test_every_ablation_maps_onto_one_builder_switch():
    from llavida_core.data.options import BuildOptions

    assert parse_ablations(None) == list(ABLATIONS) == ["full", "no_ego", "no_objects", "no_motion", "no_reasoning",
                                                        "no_meta_action"]
    assert parse_ablations("no_ego,full") == ["full", "no_ego"]
    for name in ABLATIONS:
        ab = BuildOptions(**ablation_override(name).get("options", {})).prompt.ablations
        off = [c for c in COMPONENTS if not getattr(ab, c)]
        assert off == ([] if name == "full" else [name[3:]])
    assert parse_models(["qwen25vl=/a,internvl=/b", "llava_next=/c"]) == {"qwen25vl": "/a", "internvl": "/b",
                                                                         "llava_next": "/c"}


def test_label_side_ablations_of_direct_only_data_are_flagged():
    from llavida_core.config import resolve
    from llavida_core.experiments import label_side_notes

    direct = resolve(overrides={"preset": "tiny"})  # demo profile: direct_ratio 1.0
    assert label_side_notes(direct, ["full", "no_ego"]) == []
    (note,) = label_side_notes(direct, ["full", "no_reasoning", "no_motion"])
    assert "no_motion, no_reasoning" in note or "no_reasoning, no_motion" in note
    mixed = resolve(overrides={"preset": "tiny", "data": {"options": {"direct_ratio": 0.5}}})
    assert label_side_notes(mixed, ["no_reasoning"]) == []


@pytest.mark.parametrize("argv, needle", [
    (["compare", "--backbones", "qwen25vl,nope", "--preset", "test"], "unknown backbone 'nope'; known:"),
    (["compare", "--backbones", "qwen25vl", "--preset", "huge"], "--preset must be test or tiny"),
    (["compare", "--backbones", "qwen25vl", "--preset", "test", "--models", "qwen25vl=x/y"], "not both"),
    (["compare", "--models", "qwen25vl"], "expected NAME=PATH"),
    (["compare", "--models", "qwen25vl=/does/not/exist"], "model directory not found"),
    (["compare", "--backbones", "qwen25vl,internvl", "--models", "qwen25vl=/tmp"], "no model for backbone 'internvl'"),
    (["compare", "--backbones", "qwen25vl"], "--preset"),
    (["compare", "--backbones", "qwen25vl", "--preset", "test", "--stages", "sft,x"], "'x'"),
    (["compare", "--backbones", "qwen25vl", "--preset", "test", "--dataroot", "/no/root"], "--dataroot not found"),
    (["compare", "--backbones", "qwen25vl", "--preset", "test", "--objectives", "tpo,ppo"],
     "unknown objective 'ppo'; known: tpo, grpo"),
    (["compare", "--backbones", "qwen25vl", "--preset", "test", "--objectives", "grpo", "--stages", "sft"],
     "not both"),
    (["ablate", "--backbone", "qwen25vl", "--preset", "test", "--ablations", "full,no_wheels"],
     "unknown ablation 'no_wheels'; known: full, no_ego"),
    (["ablate", "--preset", "test"], "--backbone is required"),
    (["ablate", "--backbone", "nope", "--preset", "test"], "unknown backbone 'nope'"),
])
def test_bad_input_is_one_line_exit_2(argv, needle, capsys, tmp_path):
    out = tmp_path / "exp"
    code, err = _cli([*argv, "--output", str(out)], capsys)
    assert code == 2 and needle in err and err.strip().count("\n") == 0, err
    assert not out.exists()


def test_commands_are_registered(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert "compare" in out and "ablate" in out


def test_plot_ticks_name_baselines_and_reused_rows():
    from llavida_core.experiments_report import _tick

    rows = {"full": {}, "no_reasoning": {"same_data_as": "full"}}
    assert _tick("full", rows) == "full"
    assert _tick("no_reasoning", rows) == "no_reasoning\n(= full)"
    assert _tick("constant-velocity", rows) == "constant-velocity\n(baseline)"
