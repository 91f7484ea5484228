"""End to end on the synthetic nuScenes set: build-dataset records, labels, GT maps, exports, reruns.

Checks recompute from the raw JSON tables with pyquaternion, not through llavida_core.geometry.
"""

import json
import math

import numpy as np
import pytest
from data_fixtures import built_ds, run_cli, synth_root  # noqa: F401  (session fixtures)
from pyquaternion import Quaternion

from llavida_core.data.dataset import load_dataset
from llavida_core.prompts import constant_prefix

VERSION = "v1.0-mini"


class Tables:
    """The raw nuScenes tables, indexed by token (independent of the devkit and of our reader)."""

    def __init__(self, root):
        def load(name):
            return json.loads((root / VERSION / f"{name}.json").read_text())

        self.t = {n: {r["token"]: r for r in load(n)} for n in
                  ("sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "sample_annotation",
                   "instance", "category", "scene")}
        self.lidar_of = {}
        for sd in self.t["sample_data"].values():
            cs = self.t["calibrated_sensor"][sd["calibrated_sensor_token"]]
            if sd["is_key_frame"] and self.t["sensor"][cs["sensor_token"]]["channel"] == "LIDAR_TOP":
                self.lidar_of[sd["sample_token"]] = sd
        self.anns_of = {}
        for a in self.t["sample_annotation"].values():
            self.anns_of.setdefault(a["sample_token"], []).append(a)
        self.scripts = json.loads((root / VERSION / "llavida_scripts.json").read_text())

    def lidar_pose(self, sample_token):
        sd = self.lidar_of[sample_token]
        ep, cs = self.t["ego_pose"][sd["ego_pose_token"]], self.t["calibrated_sensor"][sd["calibrated_sensor_token"]]
        return ep, cs

    def to_bev(self, sample_token, p_global):
        ep, cs = self.lidar_pose(sample_token)
        p = Quaternion(ep["rotation"]).inverse.rotate(np.asarray(p_global, float) - ep["translation"])
        return Quaternion(cs["rotation"]).inverse.rotate(p - np.asarray(cs["translation"]))

    def sensor_global(self, sample_token):
        ep, cs = self.lidar_pose(sample_token)
        return np.asarray(ep["translation"]) + Quaternion(ep["rotation"]).rotate(cs["translation"])

    def category(self, ann):
        return self.t["category"][self.t["instance"][ann["instance_token"]]["category_token"]]["name"]


@pytest.fixture(scope="module")
def tables(synth_root):  # noqa: F811
    return Tables(synth_root)


@pytest.fixture(scope="module")
def ds(built_ds):  # noqa: F811
    return load_dataset(built_ds)


def test_layout_metadata_and_splits(ds, built_ds):  # noqa: F811
    meta = ds.metadata
    assert meta["schema_version"] == 2 and meta["version"] == VERSION
    assert sorted(p.name for p in (built_ds / "records" / "val").glob("*.jsonl")) == ["scene-0103.jsonl"]
    assert sorted(p.name for p in (built_ds / "records" / "train").glob("*.jsonl")) == ["scene-0061.jsonl",
                                                                                         "scene-0553.jsonl"]
    o = meta["options"]  # BuildOptions.model_dump: every option, the prompt's nested
    assert (o["prompt"]["layout"], o["prompt"]["views"], o["direct_ratio"], o["perception"],
            o["prompt"]["variant"]) == ("paper", "all", 0.0, "gt", "default")
    assert o["prompt"]["ablations"] == {"ego": True, "objects": True, "motion": True, "reasoning": True,
                                        "meta_action": True}
    assert o["thresholds"]["straight_max_deg"] == 5.0 and o["thresholds"]["turn_min_deg"] == 20.0
    assert meta["perception"] == {"source": "gt", "details": None}
    assert ds.options.model_dump(mode="json") == o
    assert meta["splits"] == {"train": len(ds.records("train")), "val": len(ds.records("val"))}
    # val keeps every keyframe (the evaluation set); train drops those with a cut future
    assert meta["splits"]["val"] == 40 and meta["counts"]["train"]["dropped_incomplete"] == 12
    assert meta["annotator"]["name"] == "template"


def test_ego_future_matches_an_independent_recomputation(ds, tables):
    n = 0
    for split in ("train", "val"):
        for rec in ds.records(split):
            tok = rec["sample_token"]
            fut, mask = [], []
            nxt = tables.t["sample"][tok]["next"]
            for _ in range(6):
                if nxt:
                    fut.append(tables.to_bev(tok, tables.sensor_global(nxt))[:2])
                    mask.append([1.0, 1.0])
                    nxt = tables.t["sample"][nxt]["next"]
                else:
                    fut.append([0.0, 0.0])
                    mask.append([0.0, 0.0])
            assert np.abs(np.asarray(rec["ego_future"]) - np.asarray(fut)).max() < 1e-3
            assert rec["ego_future_mask"] == mask
            hist, prv = [], tables.t["sample"][tok]["prev"]
            for _ in range(4):
                hist.append(tables.to_bev(tok, tables.sensor_global(prv))[:2] if prv else [0.0, 0.0])
                prv = tables.t["sample"][prv]["prev"] if prv else ""
            assert np.abs(np.asarray(rec["ego_history"]) - np.asarray(hist[::-1])).max() < 1e-3
            n += 1
    assert n == 108
    # the GT npz holds the same trajectories
    gt = ds.gt("val")
    recs = {r["sample_token"]: r for r in ds.records("val")}
    for i, tok in enumerate(gt.tokens):
        np.testing.assert_allclose(gt.traj[i], recs[tok]["ego_future"], atol=1e-5)
        np.testing.assert_array_equal(gt.traj_mask[i], recs[tok]["ego_future_mask"])
        assert gt.meta_actions[i].tolist() == recs[tok]["meta_actions"]


def _windows(rec, t0, cumulative=False):
    t = (rec["timestamp"] - t0) * 1e-6
    labels = rec["meta_actions_cumulative"] if cumulative else rec["meta_actions"]
    for k, (lat, lon) in enumerate(labels):
        yield (t if cumulative else t + k), t + k + 1, lat, lon, rec["meta_actions_mask"][k]


def _scene(ds, tables, name):
    info = tables.scripts["scenes"][name]
    recs = [r for r in ds.records(info["split"]) if r["scene_name"] == name]
    return info, recs


@pytest.mark.parametrize("scene,manoeuvre,label", [("scene-0061", "turn_left", "TURN_LEFT"),
                                                   ("scene-0553", "turn_right", "TURN_RIGHT")])
def test_scripted_turns(ds, tables, scene, manoeuvre, label):
    info, recs = _scene(ds, tables, scene)
    assert info["template"] == manoeuvre
    phase = next(p for p in info["phases"] if p["manoeuvre"] == manoeuvre)
    lateral_phases = [p for p in info["phases"] if p["axis"] == "lateral"]
    inside = outside = 0
    for rec in recs:
        for a, b, lat, _, m in _windows(rec, info["first_timestamp"]):
            if not m:
                continue
            if phase["t_start"] + 0.25 <= a and b <= phase["t_end"] - 0.25:
                assert lat == label, (a, b, lat)
                inside += 1
            elif all(b <= p["t_start"] or a >= p["t_end"] for p in lateral_phases):
                assert lat == "STRAIGHT", (a, b, lat)
                outside += 1
    assert inside >= 2 and outside >= 10


def test_scripted_brake_to_stop(ds, tables):
    info, recs = _scene(ds, tables, "scene-0103")
    stop = next(p for p in info["phases"] if p["manoeuvre"] == "brake_to_stop")
    found = 0
    for rec in recs:
        for cumulative in (False, True):
            for a, b, _, lon, m in _windows(rec, info["first_timestamp"], cumulative):
                if lon == "BRAKE_TO_STOP":
                    # only windows that end (within a keyframe) after the car stops
                    assert a < stop["t_end"] <= b + 0.5, (a, b)
                    found += 1
                if m and b <= stop["t_start"]:
                    assert lon == "MAINTAIN", (a, b, lon)
    assert found >= 3
    # standing still: the ego speed is zero and every label is MAINTAIN
    still = [r for r in recs if (r["timestamp"] - info["first_timestamp"]) * 1e-6 > stop["t_end"] + 0.1]
    assert still and all(r["ego"]["speed_mps"] < 0.05 for r in still)
    assert all(lon == "MAINTAIN" for r in still for _, lon in r["meta_actions"])


def test_scripted_acceleration(ds, tables):
    info, recs = _scene(ds, tables, "scene-0553")
    acc = next(p for p in info["phases"] if p["manoeuvre"] == "accelerate")
    inside = 0
    for rec in recs:
        for a, b, _, lon, m in _windows(rec, info["first_timestamp"]):
            if m and acc["t_start"] <= a and b <= acc["t_end"]:
                assert lon == "ACCELERATE"
                inside += 1
    assert inside >= 2


def test_lane_change_extension(synth_root, tables, tmp_path):  # noqa: F811
    from llavida_core.data.builder import build_dataset
    from llavida_core.data.meta_actions import MetaActionConfig
    from llavida_core.data.options import BuildOptions

    opts = BuildOptions(thresholds=MetaActionConfig(change_lane=True))
    build_dataset(synth_root, VERSION, tmp_path / "DS", split="val", options=opts, progress=False)
    ds = load_dataset(tmp_path / "DS")
    assert ds.options.thresholds.change_lane is True
    info = tables.scripts["scenes"]["scene-0103"]
    phase = next(p for p in info["phases"] if p["manoeuvre"] == "lane_change_right")
    labels = {lat for r in ds.records("val") for a, b, lat, _, m in _windows(r, info["first_timestamp"], True)
              if a <= phase["t_start"] + 0.5 and b >= phase["t_end"]}
    assert "CHANGE_LANE_RIGHT" in labels
    assert not {"TURN_LEFT", "TURN_RIGHT", "CHANGE_LANE_LEFT"} & labels


def test_key_objects_within_speed_radius(ds, tables):
    from llavida_core.data.objects import DETECTION_CLASS

    for rec in ds.records("val"):
        radius = 20.0 + 1.5 * abs(rec["ego"]["speed_mps"])
        assert rec["key_object_radius_m"] == pytest.approx(radius, abs=1e-3)
        expected = {}
        for ann in tables.anns_of.get(rec["sample_token"], []):
            if tables.category(ann) not in DETECTION_CLASS:
                continue
            p = tables.to_bev(rec["sample_token"], ann["translation"])[:2]
            if math.hypot(*p) <= radius:
                expected[ann["instance_token"]] = p
        got = {o["track_id"]: o for o in rec["objects"]}
        assert set(got) == set(expected)
        dists = [math.hypot(*o["position"]) for o in rec["objects"]]
        assert dists == sorted(dists)
        for tid, p in expected.items():
            np.testing.assert_allclose(got[tid]["position"], p, atol=1e-4)
            assert got[tid]["future"] is not None and len(got[tid]["history"]) == 4


def test_records_cameras_conversation(ds, synth_root):  # noqa: F811
    rec = ds.records("val")[5]
    assert list(rec["cameras"]) == ["CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT", "CAM_FRONT", "CAM_FRONT_LEFT",
                                    "CAM_FRONT_RIGHT"]
    for view, cam in rec["cameras"].items():
        assert ds.image_path(rec, view).is_file() and view in cam["path"]
        assert np.asarray(cam["intrinsics"]).shape == (3, 3) and len(cam["sensor2ego_rotation"]) == 4
    user, assistant = rec["conversations"]
    assert [i["view"] for i in user["content"] if i["type"] == "image"] == list(rec["cameras"])
    from llavida_core.answer import parse_answer
    from llavida_core.prompts import conversation

    parsed = parse_answer(assistant["content"][0]["text"])
    np.testing.assert_allclose(parsed.trajectory, rec["ego_future"], atol=0.005 + 1e-9)
    assert [list(a) for a in parsed.meta_actions] == rec["meta_actions"]
    # the stored pieces re-render the same conversation
    assert conversation(rec, ds.options.prompt) == rec["conversations"]
    assert rec["reasoning"]["template"] is True and rec["reasoning"]["prediction"]


def _brute_map(tables, tok, future_tok, prefixes):
    c = -49.75 + 0.5 * np.arange(200)
    xs, ys = np.meshgrid(c, c)
    out = np.zeros((200, 200), dtype=bool)
    for ann in tables.anns_of.get(future_tok, []):
        if not tables.category(ann).startswith(prefixes):
            continue
        x, y = tables.to_bev(tok, ann["translation"])[:2]
        fwd = Quaternion(ann["rotation"]).rotate([1.0, 0.0, 0.0])
        ep, cs = tables.lidar_pose(tok)
        h = Quaternion(cs["rotation"]).inverse.rotate(Quaternion(ep["rotation"]).inverse.rotate(fwd))[:2]
        h = h / np.linalg.norm(h)
        w, l = ann["size"][0], ann["size"][1]
        along = (xs - x) * h[0] + (ys - y) * h[1]
        across = (xs - x) * h[1] - (ys - y) * h[0]
        out |= (np.abs(along) <= l / 2) & (np.abs(across) <= w / 2)
    return out


def test_export_gt_maps_put_the_scripted_car_where_metrics_says(ds, tables, built_ds, tmp_path):  # noqa: F811
    from llavida_core.evaluation.safe_pickle import safe_load

    out = tmp_path / "ad"
    assert 0 == run_cli(["export-gt", "--dataset", str(built_ds), "--format", "agentdriver", "--output", str(out), "--split", "val"])
    traj, uniad, stp3 = (safe_load(out / f) for f in ("gt_traj.pkl", "uniad_gt_seg.pkl", "stp3_gt_seg.pkl"))
    mask = safe_load(out / "gt_traj_mask.pkl")
    info = tables.scripts["scenes"]["scene-0103"]
    obstacle = info["notes"]["obstacle"]["instance_tokens"][0]
    recs = ds.records("val")
    assert set(traj) == {r["sample_token"] for r in recs}
    checked = 0
    for rec in recs[::7]:
        tok = rec["sample_token"]
        assert traj[tok].shape == (1, 6, 2) and mask[tok].shape == (1, 6, 2)
        assert uniad[tok].shape == (1, 6, 200, 200) and stp3[tok].shape == (1, 6, 200, 200)
        nxt = tables.t["sample"][tok]["next"]
        for k in range(6):
            if not nxt:
                assert not uniad[tok][0, k].any() and mask[tok][0, k].tolist() == [0.0, 0.0]
                continue
            want_u = _brute_map(tables, tok, nxt, ("vehicle.",))
            want_s = _brute_map(tables, tok, nxt, ("vehicle.", "human.pedestrian."))[::-1]
            np.testing.assert_array_equal(uniad[tok][0, k].astype(bool), want_u)
            np.testing.assert_array_equal(stp3[tok][0, k].astype(bool), want_s)
            # the scripted obstacle car: the cell of its centre by the point test of docs/metrics.md is set
            ann = next((a for a in tables.anns_of[nxt] if a["instance_token"] == obstacle), None)
            if ann is not None:
                x, y = tables.to_bev(tok, ann["translation"])[:2]
                if abs(x) < 49 and abs(y) < 49:
                    j, i = int((x + 49.75) / 0.5), int((y + 49.75) / 0.5)  # truncation, as the metric
                    assert uniad[tok][0, k, i, j] and stp3[tok][0, k, 199 - i, j]
                    checked += 1
            nxt = tables.t["sample"][nxt]["next"]
    assert checked >= 3
    with open(out / "gt_traj.pkl", "rb") as f:  # plain pickles of numpy arrays, as Agent-Driver's
        assert f.read(2) == b"\x80\x03"


def test_export_llava(ds, built_ds, tmp_path):  # noqa: F811
    out = tmp_path / "llava.json"
    assert 0 == run_cli(["export-llava", "--dataset", str(built_ds), "--output", str(out)])
    items = json.loads(out.read_text())
    assert len(items) == len(ds.records("train"))
    item = items[0]
    human, gpt = item["conversations"]
    assert human["from"] == "human" and gpt["from"] == "gpt"
    assert human["value"].count("<image>") == len(item["image"]) == 6
    assert human["value"].startswith("<image>\n" * 6 + "You are provided with six")
    assert gpt["value"].startswith("<prediction>")


def test_rebuild_is_byte_identical_and_resumable(synth_root, built_ds, tmp_path):  # noqa: F811
    from llavida_core.data.builder import build_dataset

    def files(root):
        return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*")
                if p.is_file() and ".cache" not in p.parts}

    ref = files(built_ds)
    assert "gt/val.npz" in ref and "metadata.json" in ref
    other = tmp_path / "DS"
    build_dataset(synth_root, VERSION, other, progress=False)
    assert files(other) == ref
    # two worker processes: the same bytes
    par = tmp_path / "DSpar"
    assert build_dataset(synth_root, VERSION, par, progress=False, workers=2)["workers"] == 2
    assert files(par) == ref
    # interrupt: one scene's output vanished -> only that scene is rebuilt, the result is identical
    (other / "records" / "train" / "scene-0553.jsonl").unlink()
    (other / "gt" / "train.npz").unlink()
    summary = build_dataset(synth_root, VERSION, other, progress=False)
    assert summary["scenes_skipped"] == 2
    assert files(other) == ref
    # other options into the same folder: refused without --overwrite
    from llavida_core.data.options import BuildOptions
    from llavida_core.errors import UserError

    with pytest.raises(UserError, match="--overwrite"):
        build_dataset(synth_root, VERSION, other, options=BuildOptions(prompt={"views": "front"}), progress=False)
    build_dataset(synth_root, VERSION, other, options=BuildOptions(prompt={"views": "front"}), overwrite=True, progress=False)
    assert load_dataset(other).options.prompt.views == "front"


def test_direct_ratio_schema_first_front(synth_root, tmp_path):  # noqa: F811
    from llavida_core.data.builder import build_dataset, is_direct
    from llavida_core.data.options import BuildOptions

    opts = BuildOptions(direct_ratio=0.5, seed=3, prompt={"layout": "schema_first", "views": "front"})
    build_dataset(synth_root, VERSION, tmp_path / "DS", split="val", options=opts, progress=False)
    ds = load_dataset(tmp_path / "DS")
    assert ds.splits == ["val"]
    recs = ds.records("val")
    flags = [r["direct"] for r in recs]
    assert flags == [is_direct(r["sample_token"], 3, 0.5) for r in recs]
    assert 8 <= sum(flags) <= 32
    prefixes = {r["conversations"][0]["content"][0]["text"] for r in recs}
    assert len(prefixes) == 1
    for r in recs:
        assert [i.get("view") for i in r["conversations"][0]["content"] if i["type"] == "image"] == ["CAM_FRONT"]
        ans = r["conversations"][1]["content"][0]["text"]
        assert ans.startswith("### Correct action:") == r["direct"]
        assert r["reasoning"]["text"]  # kept for re-rendering even when the answer is direct


def test_compact_answers_and_cm_step_history_from_the_cli(synth_root, tmp_path):  # noqa: F811
    from llavida_core.answer import parse_answer
    from llavida_core.prompts import history_cm_steps

    code = run_cli(["build-dataset", "--dataroot", str(synth_root), "--version", VERSION, "--output",
                    str(tmp_path / "DS"), "--split", "val", "--set", "prompt.layout=schema_first",
                    "--set", "prompt.views=front", "--set", "direct_ratio=1", "--set", "prompt.answer_format=compact",
                    "--set", "prompt.history_format=cm_steps", "--set", "prompt.instruction=brief"])
    assert code == 0
    ds = load_dataset(tmp_path / "DS")
    assert ds.metadata["options"]["prompt"]["history_format"] == "cm_steps" and ds.options.direct_ratio == 1.0
    assert ds.options.prompt.history_format == "cm_steps" and ds.options.prompt.answer_format == "compact"
    assert ds.options.prompt.instruction == "brief"
    assert {r["conversations"][0]["content"][0]["text"] for r in ds.records("val")} == \
        {constant_prefix(ds.options.prompt)}  # re-rendered from the metadata: the same constant text
    for r in ds.records("val"):
        text = r["conversations"][0]["content"][-1]["text"]
        steps = history_cm_steps(r["ego_history"], r["ego_history_mask"])
        assert f"history in cm steps per 0.5 s {steps}," in text and "history waypoints" not in text
        parsed = parse_answer(r["conversations"][1]["content"][0]["text"])
        assert parsed.format == "compact" and np.allclose(parsed.trajectory, r["ego_future"], atol=0.005)


def test_system_layout_from_the_cli_keeps_the_constant_text_ahead_of_the_images(synth_root, tmp_path):  # noqa: F811
    from llavida_core.modelio.samples import load_samples
    from llavida_core.plugins import load_registry

    opts = tmp_path / "options.yaml"
    opts.write_text("prompt:\n  layout: system\n  views: front\n")
    code = run_cli(["build-dataset", "--dataroot", str(synth_root), "--version", VERSION, "--output",
                    str(tmp_path / "DS"), "--split", "val", "--options", str(opts)])
    assert code == 0
    ds = load_dataset(tmp_path / "DS")
    head = constant_prefix(ds.options.prompt)
    assert ds.options.prompt.layout == "system"
    for r in ds.records("val"):
        assert [m["role"] for m in r["conversations"]] == ["system", "user", "assistant"]
        assert r["conversations"][0]["content"][0]["text"] == head
    # LLaVA-NeXT renders a turn's images before its text: the system turn still comes first
    loaded = load_registry().backbone("llava_next").preset("test")
    sample = load_samples(load_dataset(tmp_path / "DS"), "val", limit=1)[0]
    text = loaded.processor.apply_chat_template(sample.messages, tokenize=False, add_generation_prompt=True)
    assert text.index(head) < text.index("<image>") and sample.answer
