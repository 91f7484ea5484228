"""What llavida did not write is never removed or overwritten; outputs are checked before any work; lock files
never follow links; names cannot break the report's tables; JSON output never holds NaN."""

import errno
import json
import os
import shutil

import pytest
from data_fixtures import built_ds, run_cli, synth_root  # noqa: F401

from llavida_core.errors import UserError

VERSION = "v1.0-mini"


def _cli(argv, capsys):
    code = run_cli(argv)
    err = capsys.readouterr().err
    return code, err


def _one_line(code, err, *needles):
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    for needle in needles:
        assert str(needle) in err, (needle, err)


def _tree(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# ---------------------------------------------------------------- llavida train
@pytest.mark.parametrize("folder", ["dataset", "synthetic", "sft", "eval"])
def test_train_refuses_a_stage_folder_it_did_not_make(folder, tmp_path, capsys):
    run = tmp_path / "mine"
    (run / folder).mkdir(parents=True)
    (run / folder / "thesis.tex").write_text("years of work")
    target = run
    if folder == "dataset":  # and through a symlinked --output
        target = tmp_path / "link"
        target.symlink_to(run, target_is_directory=True)
    code, err = _cli(["train", "--backbone", "qwen25vl", "--preset", "test", "--output", str(target)], capsys)
    _one_line(code, err, target / folder, "no COMPLETE marker")
    assert (run / folder / "thesis.tex").read_text() == "years of work"
    assert not (run / "config.yaml").exists() and not (run / ".partial").exists()  # refused before any work


def _pipeline(run, stages):
    from llavida_core.config import resolve
    from llavida_core.training.pipeline import Pipeline

    cfg = resolve(overrides={"backbone": "qwen25vl", "preset": "test", "data": {"dataroot": str(run)}})
    return Pipeline(run, cfg, stages)


def test_a_folder_that_appears_while_a_stage_runs_is_not_replaced(tmp_path):
    run = tmp_path / "run"

    def sft(ctx):
        (ctx.work / "model.bin").write_text("trained")
        (ctx.run_dir / "sft").mkdir()
        (ctx.run_dir / "sft" / "notes.txt").write_text("user")

    with pytest.raises(UserError, match="appeared while the sft stage ran"):
        _pipeline(run, {"sft": sft}).run(["sft"], log=lambda m: None)
    assert (run / "sft" / "notes.txt").read_text() == "user"
    assert (run / ".partial" / "sft" / "model.bin").read_text() == "trained"  # kept for the rerun


def test_a_planted_partial_symlink_is_refused(tmp_path):
    victim = tmp_path / "victim"
    (victim / "sft").mkdir(parents=True)
    (victim / "sft" / "keep.txt").write_text("x")
    run = tmp_path / "run"
    run.mkdir()
    (run / ".partial").symlink_to(victim, target_is_directory=True)
    with pytest.raises(UserError, match="symbolic link"):
        _pipeline(run, {"sft": lambda ctx: None}).run(["sft"], log=lambda m: None)
    assert _tree(victim) == {"sft/keep.txt": b"x"}


def test_a_complete_marker_that_is_not_json_is_one_line(tmp_path):
    run = tmp_path / "run"
    (run / "sft").mkdir(parents=True)
    (run / "sft" / "COMPLETE").write_text("not json")
    with pytest.raises(UserError, match="not valid JSON"):
        _pipeline(run, {"sft": lambda ctx: None}).run(["sft"], log=lambda m: None)


# ---------------------------------------------------------------- build-dataset
@pytest.mark.parametrize("overwrite", [[], ["--overwrite"]])
def test_build_refuses_a_non_empty_folder_without_a_build(overwrite, tmp_path, capsys):
    out = tmp_path / "DS"
    out.mkdir()
    (out / "metadata.json").write_text('{"mine": true}')
    code, err = _cli(["build-dataset", "--dataroot", str(tmp_path / "nowhere"), "--version", VERSION,
                      "--output", str(out), *overwrite], capsys)
    _one_line(code, err, out / "metadata.json", "holds no llavida build")  # before the tables are read
    assert _tree(out) == {"metadata.json": b'{"mine": true}'}


@pytest.fixture
def ds_copy(built_ds, tmp_path):  # noqa: F811
    copy = tmp_path / "DS"
    shutil.copytree(built_ds, copy)
    return copy


@pytest.mark.parametrize("planted, named", [("records/val/mine.jsonl", "records/val/mine.jsonl"),
                                            ("gt/notes.txt", "gt/notes.txt"), ("records/test/a.jsonl", "records/test")])
def test_overwrite_refuses_files_the_build_did_not_write(planted, named, ds_copy, synth_root):  # noqa: F811
    from llavida_core.data.builder import build_dataset
    from llavida_core.data.options import BuildOptions

    (ds_copy / planted).parent.mkdir(parents=True, exist_ok=True)
    (ds_copy / planted).write_text("user data")
    before = _tree(ds_copy)
    with pytest.raises(UserError, match="was not written by a llavida build") as exc:
        build_dataset(synth_root, VERSION, ds_copy, options=BuildOptions(prompt={"views": "front"}),
                      overwrite=True, progress=False)
    assert str(exc.value).startswith(f"--overwrite: {ds_copy / named} ") and "\n" not in str(exc.value)
    assert _tree(ds_copy) == before  # nothing removed


def test_overwrite_of_a_build_made_before_the_state_listed_its_scenes(ds_copy, synth_root):  # noqa: F811
    from llavida_core.data.builder import build_dataset
    from llavida_core.data.dataset import load_dataset
    from llavida_core.data.options import BuildOptions

    state = ds_copy / ".cache" / "build.json"
    assert json.loads(state.read_text())["scenes"]["val"]  # this version records what it will write
    state.write_text(json.dumps({"fingerprint": "older"}))  # as earlier versions wrote it
    scene = next((ds_copy / "records" / "val").glob("*.jsonl"))
    (scene.parent / f".{scene.name}.abcd1234.tmp").write_text("{")  # a kill's leftover of an atomic write
    build_dataset(synth_root, VERSION, ds_copy, options=BuildOptions(prompt={"views": "front"}), overwrite=True,
                  progress=False)
    assert load_dataset(ds_copy).options.prompt.views == "front"
    assert not list((ds_copy / "records" / "val").glob(".*.tmp"))


# ---------------------------------------------------------------- outputs checked before the work
def test_an_output_that_is_an_input_is_refused(built_ds, tmp_path, capsys):  # noqa: F811
    meta = built_ds / "metadata.json"
    before = meta.read_bytes()
    code, err = _cli(["export-llava", "--dataset", str(built_ds), "--output", str(meta)], capsys)
    _one_line(code, err, "would overwrite the command's input")
    link = tmp_path / "link.json"
    link.symlink_to(meta)
    code, err = _cli(["export-llava", "--dataset", str(built_ds), "--output", str(link)], capsys)
    _one_line(code, err, "would overwrite the command's input")
    record = next((built_ds / "records" / "val").glob("*.jsonl"))
    rec_before = record.read_bytes()
    code, err = _cli(["baseline", "--kind", "constant-velocity", "--dataset", str(built_ds), "--output",
                      str(record)], capsys)
    _one_line(code, err, record)
    code, err = _cli(["export-gt", "--dataset", str(built_ds), "--output", str(built_ds / "gt")], capsys)
    _one_line(code, err, "would overwrite the command's input")
    assert meta.read_bytes() == before and record.read_bytes() == rec_before


def test_outputs_of_the_wrong_kind_are_refused_before_the_compute(built_ds, tmp_path, capsys):  # noqa: F811
    folder = tmp_path / "folder"
    folder.mkdir()
    afile = tmp_path / "afile"
    afile.write_text("x")
    nowhere = tmp_path / "nowhere"  # inputs that do not exist: the output check must answer first
    cases = [
        (["predict", "--dataset", str(nowhere), "--output", str(folder)], "is a folder"),
        (["bench", "latency", "--output", str(folder)], "is a folder"),
        (["export-llava", "--dataset", str(nowhere), "--output", str(afile / "x.json")], "is a file, not a folder"),
        (["evaluate", "--predictions", str(nowhere), "--gt-dir", str(nowhere), "--report", str(afile)],
         "is a file, not a folder"),
        (["evaluate", "--predictions", str(nowhere), "--gt-dir", str(nowhere), "--output", str(folder)],
         "is a folder"),
        (["export-gt", "--dataset", str(nowhere), "--output", str(afile)], "is a file, not a folder"),
    ]
    for argv, needle in cases:
        code, err = _cli(argv, capsys)
        _one_line(code, err, needle)
    # one of the files a folder output will hold is a folder: refused before the first is written
    out = tmp_path / "gt_out"
    (out / "uniad_gt_seg.pkl").mkdir(parents=True)
    code, err = _cli(["export-gt", "--dataset", str(built_ds), "--output", str(out)], capsys)
    _one_line(code, err, out / "uniad_gt_seg.pkl")
    assert sorted(p.name for p in out.iterdir()) == ["uniad_gt_seg.pkl"]
    assert afile.read_text() == "x"


def test_a_full_disk_is_one_line_naming_the_file_and_leaves_nothing(built_ds, tmp_path, capsys,  # noqa: F811
                                                                       monkeypatch):
    import llavida_core.io as io

    out = tmp_path / "llava.json"
    out.write_text("old")

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(io.os, "fsync", full)
    code, err = _cli(["export-llava", "--dataset", str(built_ds), "--split", "val", "--output", str(out)], capsys)
    _one_line(code, err, out, "No space left on device")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["llava.json"] and out.read_text() == "old"


# ---------------------------------------------------------------- lock files
def _planted(tmp_path, kind):
    lock = tmp_path / ".DS.lock"
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    if kind == "symlink":
        lock.symlink_to(victim)
    elif kind == "hardlink":
        os.link(victim, lock)
    elif kind == "fifo":
        os.mkfifo(lock)
    else:
        lock.write_text("my own notes\n")
    return lock, victim


@pytest.mark.parametrize("kind", ["symlink", "hardlink", "fifo", "foreign"])
def test_a_planted_lock_file_is_refused_never_written(kind, tmp_path, capsys):
    lock, victim = _planted(tmp_path, kind)
    code, err = _cli(["build-dataset", "--dataroot", str(tmp_path), "--version", VERSION,
                      "--output", str(tmp_path / "DS")], capsys)
    _one_line(code, err, lock)
    assert victim.read_text() == "precious" and not (tmp_path / "DS").exists()
    if kind == "foreign":
        assert lock.read_text() == "my own notes\n"


def test_a_stale_lock_of_llavida_is_reused(tmp_path):
    from llavida_core.io import exclusive_lock

    lock = tmp_path / ".DS.lock"
    lock.write_text("pid 12345 on some-host\n")  # a killed process's
    with exclusive_lock(lock, "dataset directory"):
        assert lock.read_text().startswith(f"pid {os.getpid()} on ")


def test_synth_nuscenes_holds_a_lock_and_never_follows_one(tmp_path, capsys):
    from llavida_core.io import exclusive_lock

    out = tmp_path / "nus"
    argv = ["synth-nuscenes", "--output", str(out), "--scenes", "1", "--no-images"]
    with exclusive_lock(tmp_path / ".nus.lock", "synthetic dataroot"):
        code, err = _cli(argv, capsys)
    _one_line(code, err, "is being written by pid")
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    (tmp_path / ".nus.lock").unlink()
    (tmp_path / ".nus.lock").symlink_to(victim)
    code, err = _cli(argv, capsys)
    _one_line(code, err, "symbolic link")
    assert victim.read_text() == "precious"


def test_synth_nuscenes_never_writes_into_a_folder_of_other_files(tmp_path, capsys):
    root = tmp_path / "nuscenes"
    (root / "can_bus").mkdir(parents=True)
    (root / "can_bus" / "scene-0061_meta.json").write_text("real CAN data")
    code, err = _cli(["synth-nuscenes", "--output", str(root), "--scenes", "1", "--no-images"], capsys)
    _one_line(code, err, root / "can_bus", "did not write")
    assert _tree(root) == {"can_bus/scene-0061_meta.json": b"real CAN data"}


# ---------------------------------------------------------------- reports and JSON
def _block(v):
    hz = {h: v for h in ("1s", "2s", "3s", "avg")}
    return {"l2": hz, "collision": hz, "num_samples": 3, "gt_collision_samples": 0, "occupancy": "gt",
            "per_step": {k: [v] * 6 for k in ("l2", "box_collision", "point_collision")}}


HOSTILE = [" a|b ", "x\ny | z", "`code` | ", "<script>alert(1)</script>", "**bold** [l](javascript:x)", "c\u2028d\re",
           "$\\frac$", "back\\|slash", "~~gone~~ &amp; #h"]


def _rendered_rows(text):
    """The first table of ``text`` as a CommonMark + GFM-tables renderer (markdown-it, typer's) shows it."""
    import re

    from markdown_it import MarkdownIt

    html = MarkdownIt("commonmark").enable(["table", "strikethrough"]).render(text)
    table = html.split("</table>")[0]
    return [re.findall(r"<t[dh][^>]*>(.*?)</t[dh]>", row, re.S) for row in re.findall(r"<tr>(.*?)</tr>", table, re.S)]


def test_names_cannot_break_the_report_tables(tmp_path):
    import html

    from llavida_core.evaluation.report import markdown, plot_horizons

    out = {"stp3": _block(1.0), "uniad": _block(2.0),
           "coverage": {"complete": True, "missing": 0, "unparsed": 0, "extra_tokens": 0}}
    rows = _rendered_rows(markdown(out, {name: out for name in HOSTILE[1:]}, name=HOSTILE[0]))
    assert len(rows) == 1 + len(HOSTILE) and {len(r) for r in rows} == {len(rows[0])}  # no row split or merged
    shown = [r[0] for r in rows[1:]]
    # each name is shown as its literal text (line breaks as spaces): no markup, link, code or HTML
    assert shown == [f"<strong>{html.escape(HOSTILE[0].strip(), quote=False)}</strong>"] + [
        html.escape(" ".join(n.replace("\u2028", " ").replace("\r", " ").split("\n")).strip(), quote=False)
        for n in HOSTILE[1:]]
    plot_horizons(out, tmp_path / "h.png", {n: out for n in HOSTILE[1:]}, name=HOSTILE[6])  # no mathtext error
    assert (tmp_path / "h.png").stat().st_size > 0


def test_evaluate_refuses_empty_and_repeated_row_names(tmp_path, capsys):
    other = tmp_path / "other.json"
    other.write_text("{}")
    base = ["evaluate", "--predictions", str(tmp_path / "p.json"), "--gt-dir", str(tmp_path)]
    code, err = _cli([*base, "--name", " "], capsys)
    _one_line(code, err, "--name must not be empty")
    code, err = _cli([*base, "--compare", f"a={other}", "--compare", f"a={other}"], capsys)
    _one_line(code, err, "given twice")
    code, err = _cli([*base, "--compare", f"model={other}"], capsys)
    _one_line(code, err, "given twice")


def test_json_output_never_holds_nan(tmp_path, capsys):
    from llavida_core.commands.bench_inference_cmd import _emit
    from llavida_core.io import dumps

    with pytest.raises(ValueError, match="non-finite"):
        dumps({"x": float("nan")})
    with pytest.raises(ValueError, match="non-finite"):
        _emit({"median_ms": float("inf")}, True, None)
    assert "NaN" not in capsys.readouterr().out
    code, err = _cli(["perception", "check", "--detections", str(tmp_path / "d.json"), "--dataroot", str(tmp_path),
                      "--min-score", "nan", "--json"], capsys)
    _one_line(code, err, "--min-score must be a finite number")


def test_a_stage_model_folder_planted_as_a_symlink_is_refused_and_its_target_kept(tmp_path):
    from llavida_core.modelio.saved import save_model

    target = tmp_path / "users_folder"
    target.mkdir()
    (target / "thesis.tex").write_text("mine")
    model_dir = tmp_path / "partial" / "model"
    model_dir.parent.mkdir()
    model_dir.symlink_to(target, target_is_directory=True)
    with pytest.raises(UserError, match="symbolic link"):
        save_model(object(), model_dir, backbone="qwen25vl", data_options=None, stage="sft")
    assert (target / "thesis.tex").read_text() == "mine"
