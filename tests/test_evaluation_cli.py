"""`llavida evaluate`, `llavida baseline`, `llavida bench evaluator` end to end, OUT.json against its schema."""

import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from llavida_core.answer import format_answer
from llavida_core.cli import main
from llavida_core.evaluation import GroundTruth, save_gt_npz
from llavida_core.evaluation.report import project_bev_to_image

SCHEMA = json.loads((Path(__file__).resolve().parents[1] / "docs" / "evaluate-output.schema.json").read_text())

# A nuScenes-like CAM_FRONT: 1600 x 900, looking forward (+x of the ego), 1.5 m above the ground.
CAM_FRONT = {"path": "samples/CAM_FRONT/img.png", "intrinsics": [[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]],
             "sensor2ego_translation": [1.70, 0.016, 1.51],
             "sensor2ego_rotation": [0.5, -0.5, 0.5, -0.5],  # camera z forward, x right, y down
             "ego2global_translation": [0, 0, 0], "ego2global_rotation": [1, 0, 0, 0]}


def cli(args, capsys):
    with pytest.raises(SystemExit) as exc:
        main(args)
    captured = capsys.readouterr()
    return exc.value.code, captured.out, captured.err


def record(token, speed, yaw_rate=0.0, goal="go straight", split="val"):
    history = [[0.0, -speed * dt] for dt in (2.0, 1.5, 1.0, 0.5)]
    future = [[0.0, speed * 0.5 * k] for k in range(1, 7)]
    return {"sample_token": token, "scene_token": "s", "scene_name": "scene-0001", "split": split,
            "timestamp": 0,
            "ego": {"speed_mps": speed, "acceleration_mps2": 0.0, "yaw_rate_radps": yaw_rate,
                    "heading_global_rad": 0.0, "mission_goal": goal},
            "ego_history": history, "ego_history_mask": [1, 1, 1, 1], "ego_future": future,
            "ego_future_mask": [[1, 1]] * 6, "meta_actions": [["STRAIGHT", "MAINTAIN"]] * 3,
            "cameras": {"CAM_FRONT": CAM_FRONT}}


@pytest.fixture
def dataset(tmp_path):
    """A tiny dataset dir: records for train/val, the GT npz, metadata and a front image."""
    from PIL import Image

    ds = tmp_path / "ds"
    rng = np.random.default_rng(0)
    for split, n in (("train", 40), ("val", 6)):
        recs = [record(f"{split}{i:03d}", float(rng.uniform(1, 12)), split=split) for i in range(n)]
        folder = ds / "records" / split
        folder.mkdir(parents=True)
        for name, chunk in (("scene-0001.jsonl", recs[: n // 2]), ("scene-0002.jsonl", recs[n // 2:])):
            (folder / name).write_text("".join(json.dumps(r) + "\n" for r in chunk))
        traj = np.array([r["ego_future"] for r in recs], np.float32)
        dense = np.zeros((n, 6, 200, 200), bool)
        dense[0, :, 140:150, 95:105] = True  # an object 20 m ahead in sample 0 (UniAD layout)
        gt = GroundTruth([r["sample_token"] for r in recs], traj, np.ones_like(traj),
                         {"uniad": np.packbits(dense, axis=-1), "stp3": np.packbits(dense[:, :, ::-1], axis=-1)},
                         meta_actions=np.array([r["meta_actions"] for r in recs]))
        save_gt_npz(ds / "gt" / f"{split}.npz", gt)
    (ds / "metadata.json").write_text(json.dumps({"schema_version": 1, "dataroot": str(tmp_path / "root")}))
    img = tmp_path / "root" / CAM_FRONT["path"]
    img.parent.mkdir(parents=True)
    Image.fromarray(np.full((90, 160, 3), 120, np.uint8)).resize((1600, 900)).save(img)
    return ds


def test_evaluate_writes_schema_valid_output_and_a_report(dataset, tmp_path, capsys):
    val = [json.loads(line) for f in sorted((dataset / "records" / "val").glob("*.jsonl")) for line in f.open()]
    rows = [{"token": r["sample_token"], "text": format_answer(np.array(r["ego_future"]) * 1.2 + [0.5, 0],
                                                                 r["meta_actions"])} for r in val]
    pred = tmp_path / "answers.jsonl"
    pred.write_text("".join(json.dumps(r) + "\n" for r in rows))
    code, _, err = cli(["baseline", "--kind", "constant-velocity", "--dataset", str(dataset),
                        "--output", str(tmp_path / "cv.json")], capsys)
    assert code == 0, err
    cli(["evaluate", "--predictions", str(tmp_path / "cv.json"), "--gt-dir", str(dataset),
         "--output", str(tmp_path / "cv_out.json")], capsys)
    out_path, report = tmp_path / "out.json", tmp_path / "report"
    code, _, err = cli(["evaluate", "--predictions", str(pred), "--gt-dir", str(dataset), "--output",
                        str(out_path), "--report", str(report), "--dataset", str(dataset),
                        "--compare", f"constant-velocity={tmp_path / 'cv_out.json'}"], capsys)
    assert code == 0, err
    out = json.loads(out_path.read_text())
    jsonschema.validate(out, SCHEMA)
    assert list(out) == ["schema_version", "stp3", "uniad", "meta_action", "coverage"]
    assert out["coverage"]["complete"] is True
    assert out["uniad"]["occupancy"] == "llavida:gt/val.npz"
    assert out["meta_action"]["lateral"]["cumulative"]["3s"] == 100.0
    text = (report / "report.md").read_text()
    assert "| **model** |" in text and "| constant-velocity |" in text
    assert "worst_front.png" in text
    for png in ("horizons.png", "worst_bev.png", "worst_front.png"):
        assert (report / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    cv = json.loads((tmp_path / "cv_out.json").read_text())
    jsonschema.validate(cv, SCHEMA)
    assert "meta_action" not in cv
    assert cv["uniad"]["l2"]["avg"] < 1e-6  # constant speed records: constant velocity is exact


def test_evaluate_is_byte_identical_across_runs_and_one_protocol_only(dataset, tmp_path, capsys):
    cli(["baseline", "--kind", "constant-velocity-yaw", "--dataset", str(dataset), "--output",
         str(tmp_path / "p.json")], capsys)
    for k in (1, 2):
        code, _, err = cli(["evaluate", "--predictions", str(tmp_path / "p.json"), "--gt-dir", str(dataset),
                            "--protocol", "uniad", "--output", str(tmp_path / f"o{k}.json")], capsys)
        assert code == 0, err
    assert (tmp_path / "o1.json").read_bytes() == (tmp_path / "o2.json").read_bytes()
    out = json.loads((tmp_path / "o1.json").read_text())
    jsonschema.validate(out, SCHEMA)
    assert "stp3" not in out and "uniad" in out


def test_missing_prediction_exits_2_naming_the_token(dataset, tmp_path, capsys):
    preds = {f"val{i:03d}": [[0, 1]] * 6 for i in range(6) if i != 3}
    (tmp_path / "p.json").write_text(json.dumps(preds))
    code, _, err = cli(["evaluate", "--predictions", str(tmp_path / "p.json"), "--gt-dir", str(dataset)], capsys)
    assert code == 2
    assert "val003" in err and err.count("\n") == 1 and "Traceback" not in err
    code, out, err = cli(["evaluate", "--predictions", str(tmp_path / "p.json"), "--gt-dir", str(dataset),
                          "--allow-missing", "--json"], capsys)
    assert code == 0
    result = json.loads(out)
    jsonschema.validate(result, SCHEMA)
    assert result["coverage"]["complete"] is False and result["coverage"]["missing"] == 1
    assert result["stp3"]["num_samples"] == 5
    code, _, err = cli(["evaluate", "--predictions", str(tmp_path / "p.json"), "--gt-dir", str(dataset),
                        "--protocol", "vad"], capsys)
    assert code == 2 and "unknown protocol" in err


def test_baselines_on_straight_records(dataset, tmp_path, capsys):
    from llavida_core.evaluation.baselines import constant_velocity, constant_velocity_yaw, run_baseline

    r = record("t", 10.0)
    np.testing.assert_allclose(constant_velocity(r), np.array(r["ego_future"]), atol=1e-12)
    np.testing.assert_allclose(constant_velocity_yaw(r), np.array(r["ego_future"]), atol=1e-12)
    masked = {**r, "ego_history_mask": [1, 1, 1, 0]}
    np.testing.assert_allclose(constant_velocity(masked)[-1], [0.0, 30.0])
    turning = constant_velocity_yaw(record("t", 10.0, yaw_rate=0.3))
    assert turning[-1, 0] < -1.0 and 0 < turning[-1, 1] < 30.0  # left turn: negative x
    np.testing.assert_allclose(np.hypot(*np.diff(np.vstack([[0, 0], turning]), axis=0).T), 5.0, rtol=1e-2)
    a = run_baseline("ego-mlp", dataset, "val", seed=0)
    b = run_baseline("ego-mlp", dataset, "val", seed=0)
    assert a == b and len(a) == 6
    truth = {r["sample_token"]: r["ego_future"] for f in (dataset / "records" / "val").glob("*.jsonl")
             for r in map(json.loads, f.open())}
    err = np.mean([np.abs(np.array(a[t]) - np.array(truth[t])).max() for t in a])
    assert err < 2.0  # it learnt y = speed * t from 40 samples
    code, _, err_text = cli(["baseline", "--kind", "oracle", "--dataset", str(dataset), "--output",
                             str(tmp_path / "x.json")], capsys)
    assert code == 2 and "unknown baseline" in err_text


def test_bench_evaluator_json(capsys):
    code, out, _ = cli(["bench", "evaluator", "--samples", "50", "--json"], capsys)
    assert code == 0
    result = json.loads(out)
    assert result["samples"] == 50 and result["identical"] is True
    assert result["peak_rss_mb"] > 0


def test_bench_app_is_extensible():
    from typer.testing import CliRunner

    from llavida_core.cli import make_app
    from llavida_core.commands.bench_cmd import add_bench_command, bench_app

    def probe():
        """A test benchmark."""
        print("probe ran")

    add_bench_command("probe-test", probe)
    add_bench_command("probe-test", probe)  # idempotent
    try:
        assert sum(c.name == "probe-test" for c in bench_app().registered_commands) == 1
        result = CliRunner().invoke(make_app(), ["bench", "probe-test"])
        assert result.exit_code == 0 and "probe ran" in result.output
    finally:
        bench_app().registered_commands[:] = [c for c in bench_app().registered_commands if c.name != "probe-test"]


def test_front_camera_projection_puts_the_road_ahead_below_the_horizon():
    uv, front = project_bev_to_image([[0.0, 10.0], [0.0, 40.0], [3.0, 10.0], [0.0, -10.0]], CAM_FRONT)
    assert front.tolist() == [True, True, True, False]
    assert abs(uv[0, 0] - 816.3) < 30 and abs(uv[1, 0] - 816.3) < 30  # straight ahead: image centre column
    assert uv[0, 1] > uv[1, 1] > 491.5  # nearer ground is lower in the image, all below the horizon
    assert uv[2, 0] > uv[0, 0]  # x right in BEV is right in the image


def test_evaluate_compare_pairs_on_shared_tokens(dataset, tmp_path, capsys):
    from llavida_core.data.npz import save_arrays
    from llavida_core.evaluation import per_sample
    from llavida_core.evaluation.comparisons import per_sample_path

    for kind in ("constant-velocity", "constant-velocity-yaw"):
        cli(["baseline", "--kind", kind, "--dataset", str(dataset), "--output", str(tmp_path / f"{kind}.json")], capsys)
    a = tmp_path / "a.json"
    code, _, err = cli(["evaluate", "--predictions", str(tmp_path / "constant-velocity.json"), "--gt-dir",
                        str(dataset), "--output", str(a)], capsys)
    assert code == 0, err
    kept = per_sample.read(per_sample_path(a))
    assert kept["uniad_l2"].shape[1] == 6 and kept["parsed"].all()
    code, out, err = cli(["evaluate", "--predictions", str(tmp_path / "constant-velocity-yaw.json"), "--gt-dir",
                          str(dataset), "--output", str(tmp_path / "b.json"), "--name", "yaw",
                          "--compare", f"cv={a}"], capsys)
    assert code == 0, err
    line = next(x for x in out.splitlines() if x.startswith("paired on"))
    assert f"paired on {len(kept['tokens'])} shared tokens: yaw vs cv: UniAD avg L2" in line
    assert line.endswith(("better", "worse", "not distinguishable"))
    # a per-sample file of other samples shares no token with these: one line, exit 2
    other = dict(kept)
    other["tokens"] = np.array([f"x{i}" for i in range(len(kept["tokens"]))])
    save_arrays(per_sample_path(a), other)
    code, _, err = cli(["evaluate", "--predictions", str(tmp_path / "constant-velocity-yaw.json"), "--gt-dir",
                        str(dataset), "--compare", f"cv={a}"], capsys)
    assert code == 2 and "share no sample token" in err and len(err.strip().splitlines()) == 1
    # a hand-edited per-sample file: one line naming the file and field
    other = dict(kept)
    other["uniad_l2"] = -kept["uniad_l2"]
    save_arrays(per_sample_path(a), other)
    code, _, err = cli(["evaluate", "--predictions", str(tmp_path / "constant-velocity-yaw.json"), "--gt-dir",
                        str(dataset), "--compare", f"cv={a}"], capsys)
    assert code == 2 and "'uniad_l2'" in err and "negative" in err
