"""build-dataset / export errors: exit 2 with one line naming the file, never a traceback."""

import json
import shutil

import pytest
from data_fixtures import run_cli, synth_root  # noqa: F401  (session fixture)


@pytest.fixture
def root_copy(synth_root, tmp_path):  # noqa: F811
    dst = tmp_path / "root"
    shutil.copytree(synth_root, dst)
    return dst


def _build(capsys, root, out, *extra):
    code = run_cli(["build-dataset", "--dataroot", str(root), "--version", "v1.0-mini", "--output", str(out), *extra])
    err = capsys.readouterr().err.strip()
    return code, err


def _one_line(err):
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1, err
    return err


def test_missing_dataroot(capsys, tmp_path):
    code, err = _build(capsys, tmp_path / "nope", tmp_path / "DS")
    assert code == 2 and str(tmp_path / "nope") in _one_line(err)


def test_missing_table(capsys, root_copy, tmp_path):
    (root_copy / "v1.0-mini" / "instance.json").unlink()
    code, err = _build(capsys, root_copy, tmp_path / "DS")
    assert code == 2 and "instance.json" in _one_line(err)


def test_broken_table_json(capsys, root_copy, tmp_path):
    (root_copy / "v1.0-mini" / "sample.json").write_text("[{")
    code, err = _build(capsys, root_copy, tmp_path / "DS")
    assert code == 2 and "not valid JSON" in _one_line(err)


def test_missing_image(capsys, root_copy, tmp_path):
    sample_data = json.loads((root_copy / "v1.0-mini" / "sample_data.json").read_text())
    victim = next(sd["filename"] for sd in sample_data if "CAM_BACK_LEFT" in sd["filename"])
    (root_copy / victim).unlink()
    code, err = _build(capsys, root_copy, tmp_path / "DS")
    assert code == 2 and victim in _one_line(err)
    # --no-check-images builds anyway
    code, _ = _build(capsys, root_copy, tmp_path / "DS2", "--no-check-images")
    assert code == 0


def test_version_mismatch(capsys, root_copy, tmp_path):
    code = run_cli(["build-dataset", "--dataroot", str(root_copy), "--version", "v1.0-trainval",
                    "--output", str(tmp_path / "DS")])
    err = _one_line(capsys.readouterr().err.strip())
    assert code == 2 and str(root_copy / "v1.0-trainval") in err and "v1.0-mini" in err


def test_missing_map_mask(capsys, root_copy, tmp_path):
    for png in (root_copy / "maps").glob("*.png"):
        png.unlink()
    code, err = _build(capsys, root_copy, tmp_path / "DS")
    assert code == 2 and ".png" in _one_line(err)


def test_bad_options(capsys, synth_root, tmp_path):  # noqa: F811
    code, err = _build(capsys, synth_root, tmp_path / "DS", "--layout", "fancy")
    assert code == 2 and "layout" in _one_line(err)
    code, err = _build(capsys, synth_root, tmp_path / "DS", "--direct-ratio", "1.5")
    assert code == 2 and "direct_ratio" in _one_line(err)
    bad = tmp_path / "t.yaml"
    bad.write_text("straight_deg: 3\n")
    code, err = _build(capsys, synth_root, tmp_path / "DS", "--thresholds", str(bad))
    assert code == 2 and "straight_deg" in _one_line(err)
    code, err = _build(capsys, synth_root, tmp_path / "DS", "--perception", "nosuch")
    assert code == 2 and "nosuch" in _one_line(err)


def test_openai_without_key(capsys, synth_root, tmp_path, monkeypatch):  # noqa: F811
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    code, err = _build(capsys, synth_root, tmp_path / "DS", "--annotator", "openai")
    assert code == 2 and "OPENAI_API_KEY" in _one_line(err)


def test_export_errors(capsys, tmp_path):
    code = run_cli(["export-gt", "--dataset", str(tmp_path / "none"), "--output", str(tmp_path / "o")])
    assert code == 2 and "metadata.json" in _one_line(capsys.readouterr().err.strip())
    code = run_cli(["export-llava", "--dataset", str(tmp_path / "none"), "--output", str(tmp_path / "o.json")])
    assert code == 2 and "metadata.json" in _one_line(capsys.readouterr().err.strip())


@pytest.mark.parametrize("flag,value", [("--history-format", "metres"), ("--answer-format", "short")])
def test_bad_prompt_format_option(capsys, synth_root, tmp_path, flag, value):  # noqa: F811
    code, err = _build(capsys, synth_root, tmp_path / "DS", flag, value)
    assert code == 2 and flag.strip("-").replace("-", "_") in _one_line(err)
    assert not (tmp_path / "DS").exists()
