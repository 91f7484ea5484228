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
    # check_images=false builds anyway
    code, _ = _build(capsys, root_copy, tmp_path / "DS2", "--set", "check_images=false")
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
    code, err = _build(capsys, synth_root, tmp_path / "DS", "--set", "prompt.layout=fancy")
    assert code == 2 and "prompt.layout" in _one_line(err)
    code, err = _build(capsys, synth_root, tmp_path / "DS", "--set", "prompt.veiws=front")
    assert code == 2 and "prompt.veiws: unknown build option" in _one_line(err)
    code, err = _build(capsys, synth_root, tmp_path / "DS", "--set", "direct_ratio=1.5")
    assert code == 2 and "direct_ratio" in _one_line(err)
    code, err = _build(capsys, synth_root, tmp_path / "DS", "--set", "l0=.inf")
    assert code == 2 and "l0" in _one_line(err)
    code, err = _build(capsys, synth_root, tmp_path / "DS", "--set", "views")
    assert code == 2 and "KEY=VALUE" in _one_line(err)
    bad = tmp_path / "t.yaml"
    bad.write_text("thresholds:\n  straight_deg: 3\n")
    code, err = _build(capsys, synth_root, tmp_path / "DS", "--options", str(bad))
    assert code == 2 and "thresholds.straight_deg" in _one_line(err)
    bad.write_text("- a list\n")
    code, err = _build(capsys, synth_root, tmp_path / "DS", "--options", str(bad))
    assert code == 2 and str(bad) in _one_line(err) and "mapping" in err
    code, err = _build(capsys, synth_root, tmp_path / "DS", "--options", str(tmp_path / "none.yaml"))
    assert code == 2 and "none.yaml" in _one_line(err)
    bad.write_text("a: &a [1, 2]\nperception_options: {x: [*a, *a]}\n")  # would expand into metadata.json
    code, err = _build(capsys, synth_root, tmp_path / "DS", "--options", str(bad))
    assert code == 2 and "YAML aliases" in _one_line(err)
    code, err = _build(capsys, synth_root, tmp_path / "DS", "--perception", "nosuch")
    assert code == 2 and "nosuch" in _one_line(err)
    assert not (tmp_path / "DS").exists()


def test_options_file_and_set_compose(synth_root, tmp_path):  # noqa: F811
    from llavida_core.data.dataset import load_dataset

    opts = tmp_path / "o.yaml"
    opts.write_text("prompt:\n  layout: schema_first\n  views: all\ndirect_ratio: 0.5\n")
    code = run_cli(["build-dataset", "--dataroot", str(synth_root), "--version", "v1.0-mini", "--split", "val",
                    "--output", str(tmp_path / "DS"), "--options", str(opts), "--set", "prompt.views=front",
                    "--set", "prompt.ablations.ego=false"])
    assert code == 0
    got = load_dataset(tmp_path / "DS").options  # --set over the file, the file over the defaults
    assert (got.prompt.layout, got.prompt.views, got.direct_ratio, got.prompt.ablations.ego) == (
        "schema_first", "front", 0.5, False)


def test_openai_without_key(capsys, synth_root, tmp_path, monkeypatch):  # noqa: F811
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    code, err = _build(capsys, synth_root, tmp_path / "DS", "--set", "annotator=openai")
    assert code == 2 and "OPENAI_API_KEY" in _one_line(err)


def test_export_errors(capsys, tmp_path):
    code = run_cli(["export-gt", "--dataset", str(tmp_path / "none"), "--output", str(tmp_path / "o")])
    assert code == 2 and "metadata.json" in _one_line(capsys.readouterr().err.strip())
    code = run_cli(["export-llava", "--dataset", str(tmp_path / "none"), "--output", str(tmp_path / "o.json")])
    assert code == 2 and "metadata.json" in _one_line(capsys.readouterr().err.strip())


@pytest.mark.parametrize("key,value", [("history_format", "metres"), ("answer_format", "short")])
def test_bad_prompt_format_option(capsys, synth_root, tmp_path, key, value):  # noqa: F811
    code, err = _build(capsys, synth_root, tmp_path / "DS", "--set", f"prompt.{key}={value}")
    assert code == 2 and f"prompt.{key}" in _one_line(err)
    assert not (tmp_path / "DS").exists()


def test_a_cycle_in_the_sample_chain_is_an_error_not_a_hang(capsys, root_copy, tmp_path):
    path = root_copy / "v1.0-mini" / "sample.json"
    samples = json.loads(path.read_text())
    scene = samples[0]["scene_token"]
    chain = [s for s in samples if s["scene_token"] == scene]
    last = next(s for s in chain if not s["next"])
    last["next"] = chain[0]["token"] if chain[0]["token"] != last["token"] else last["token"]
    path.write_text(json.dumps(samples))
    code, err = _build(capsys, root_copy, tmp_path / "DS")
    assert code == 2 and "sample.json" in _one_line(err) and "loops back" in err


def test_a_non_finite_ego_pose_is_an_error(capsys, root_copy, tmp_path):
    path = root_copy / "v1.0-mini" / "ego_pose.json"
    poses = json.loads(path.read_text())
    poses[len(poses) // 2]["translation"][0] = float("nan")
    path.write_text(json.dumps(poses))  # python writes NaN; the devkit's json.load reads it
    code, err = _build(capsys, root_copy, tmp_path / "DS")
    assert code == 2 and "ego_pose.json" in _one_line(err) and "non-finite" in err


@pytest.mark.parametrize("filename", ["../../../../tmp/secret", "/etc/hostname"])
def test_a_sample_data_path_outside_the_dataroot_is_refused(capsys, root_copy, tmp_path, filename):
    path = root_copy / "v1.0-mini" / "sample_data.json"
    rows = json.loads(path.read_text())
    cam = next(r for r in rows if "CAM_FRONT/" in r["filename"] and r["is_key_frame"])
    cam["filename"] = filename
    path.write_text(json.dumps(rows))
    code, err = _build(capsys, root_copy, tmp_path / "DS")
    assert code == 2 and "sample_data.json" in _one_line(err) and "not a path inside the dataroot" in err


def test_a_broken_can_bus_file_is_an_error_and_missing_ones_are_counted(capsys, root_copy, tmp_path):
    files = sorted((root_copy / "can_bus").glob("*_pose.json"))
    files[0].write_text('{"broken": ')
    code, err = _build(capsys, root_copy, tmp_path / "DS")
    assert code == 2 and files[0].name in _one_line(err) and "CAN-bus" in err
    files[0].unlink()  # no CAN data for that scene: its states come from the poses, and the summary says so
    code, err = _build(capsys, root_copy, tmp_path / "DS2")
    assert code == 0
    counts = json.loads((tmp_path / "DS2" / "metadata.json").read_text())["counts"]
    assert sum(c["state_from_poses"] for c in counts.values()) > 0


@pytest.mark.parametrize("size", [[-3.0, 4.0, 1.5], [2.0, 1e9, 1.5]])
def test_a_box_size_that_is_not_a_size_is_refused(capsys, root_copy, tmp_path, size):
    path = root_copy / "v1.0-mini" / "sample_annotation.json"
    anns = json.loads(path.read_text())
    anns[0]["size"] = size
    path.write_text(json.dumps(anns))
    code, err = _build(capsys, root_copy, tmp_path / "DS")
    assert code == 2 and "sample_annotation.json" in _one_line(err) and anns[0]["token"] in err


def test_a_scene_name_used_twice_is_refused(capsys, root_copy, tmp_path):
    path = root_copy / "v1.0-mini" / "scene.json"
    scenes = json.loads(path.read_text())
    scenes[1]["name"] = scenes[0]["name"]
    path.write_text(json.dumps(scenes))
    code, err = _build(capsys, root_copy, tmp_path / "DS")
    assert code == 2 and "used twice" in _one_line(err)
