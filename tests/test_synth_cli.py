"""`llavida synth-nuscenes`: bad input is one line and exit 2; the summary reports what was written."""

import json

import pytest

from llavida_core.cli import main


def _run(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    out, err = capsys.readouterr()
    return exc.value.code, out, err


@pytest.mark.parametrize("args, message", [
    (["--scenes", "11"], "--scenes must be between 1 and 10"),
    (["--scenes", "0"], "--scenes must be"),
    (["--version", "v1.0-test"], "--version must be one of"),
    (["--density", "-1"], "--density must be"),
    (["--seed", "-3"], "--seed must be"),
    (["--image-size", "320"], "--image-size must look like"),
    (["--image-size", "8x8"], "--image-size must look like"),
    (["--jpeg-quality", "0"], "--jpeg-quality"),
])
def test_bad_arguments_exit_2_with_one_line(tmp_path, capsys, args, message):
    code, _, err = _run(["synth-nuscenes", "--output", str(tmp_path / "out"), *args], capsys)
    assert code == 2
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "out").exists()  # nothing written on bad arguments


def test_unwritable_or_foreign_output_exits_2(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("x")
    code, _, err = _run(["synth-nuscenes", "--output", str(afile)], capsys)
    assert code == 2 and "not a folder" in err
    code, _, err = _run(["synth-nuscenes", "--output", str(afile / "sub")], capsys)
    assert code == 2 and "cannot create" in err and len(err.strip().splitlines()) == 1
    real = tmp_path / "real"
    (real / "v1.0-mini").mkdir(parents=True)
    (real / "v1.0-mini" / "scene.json").write_text("[]")
    code, _, err = _run(["synth-nuscenes", "--output", str(real)], capsys)
    assert code == 2 and "refusing to overwrite" in err
    assert (real / "v1.0-mini" / "scene.json").read_text() == "[]"
    code, _, err = _run(["synth-nuscenes"], capsys)  # --output is required
    assert code == 2


def test_cli_writes_a_loadable_set_and_reports_it(tmp_path, capsys):
    root = tmp_path / "ds"
    code, out, _ = _run(["synth-nuscenes", "--output", str(root), "--scenes", "2", "--seed", "5", "--density", "4",
                         "--image-size", "96x54", "--json"], capsys)
    assert code in (0, None)
    summary = json.loads(out)
    assert summary["splits"] == {"train": 1, "val": 1}
    assert [s["name"] for s in summary["scenes"]] == ["scene-0061", "scene-0103"]
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version="v1.0-mini", dataroot=str(root), verbose=False)
    assert len(nusc.sample_annotation) == summary["tables"]["sample_annotation"] > 0
    sd = nusc.get("sample_data", nusc.sample[0]["data"]["CAM_FRONT"])
    assert (sd["width"], sd["height"]) == (96, 54)
    # A second version in the same root must share the options (mini and trainval share samples/).
    code, _, err = _run(["synth-nuscenes", "--output", str(root), "--version", "v1.0-trainval", "--scenes", "1",
                         "--seed", "6"], capsys)
    assert code == 2 and "other options" in err


def test_no_images_writes_tables_and_can_bus_only(tmp_path, capsys):
    root = tmp_path / "ds"
    code, out, _ = _run(["synth-nuscenes", "--output", str(root), "--scenes", "1", "--no-images",
                         "--version", "v1.0-trainval"], capsys)
    assert code in (0, None) and "1 scenes" in out
    assert not (root / "samples").exists()
    assert min(p.name for p in (root / "can_bus").iterdir()).startswith("scene-0001_")
    from nuscenes.can_bus.can_bus_api import NuScenesCanBus
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version="v1.0-trainval", dataroot=str(root), verbose=False)
    assert len(nusc.sample) == 40
    assert len(NuScenesCanBus(dataroot=str(root)).get_messages("scene-0001", "vehicle_monitor")) >= 40
