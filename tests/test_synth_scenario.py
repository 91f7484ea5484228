"""Scripted manoeuvres show in the poses with the meta-actions they promise (docs/data-format.md "Meta-actions")."""

import json
import math

import numpy as np
import pytest

from llavida_core.data.synth import SCRIPTS_FILE, synthesize
from llavida_core.data.synth.scenario import TEMPLATE_NAMES

VERSION = "v1.0-mini"


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Every template once (six scenes), tables only, nuScenes-like density."""
    root = tmp_path_factory.mktemp("synth_scen")
    summary = synthesize(root, scenes=6, version=VERSION, seed=11, density=60, images=False)
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version=VERSION, dataroot=str(root), verbose=False)
    scripts = json.loads((root / VERSION / SCRIPTS_FILE).read_text())["scenes"]
    return nusc, scripts, summary


def _yaw(q):
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _track(nusc, scene):
    """Keyframe times (s after the first), LIDAR_TOP ego positions and yaws."""
    tok, t, xy, yaw, toks = scene["first_sample_token"], [], [], [], []
    t0 = None
    while tok:
        s = nusc.get("sample", tok)
        ego = nusc.get("ego_pose", nusc.get("sample_data", s["data"]["LIDAR_TOP"])["ego_pose_token"])
        t0 = s["timestamp"] if t0 is None else t0
        t.append((s["timestamp"] - t0) / 1e6)
        xy.append(ego["translation"][:2])
        yaw.append(_yaw(ego["rotation"]))
        toks.append(tok)
        tok = s["next"]
    return np.array(t), np.array(xy), np.unwrap(np.array(yaw)), toks


def _speed(t, xy):
    """Speed from the 2 Hz poses, central differences (one-sided at the ends)."""
    return np.gradient(xy, t, axis=0, edge_order=1).__pow__(2).sum(axis=1) ** 0.5


def _lateral(dyaw_deg):
    a = abs(dyaw_deg)
    if a < 5:
        return "STRAIGHT"
    side = "LEFT" if dyaw_deg > 0 else "RIGHT"
    return ("VEER_" if a < 20 else "TURN_") + side


def _longitudinal(v0, v1):
    dv = v1 - v0
    if v1 < 0.1 and dv <= -0.5:
        return "BRAKE_TO_STOP"
    if dv <= -0.25:
        return "DECELERATE"
    if dv >= 0.25:
        return "ACCELERATE"
    return "MAINTAIN"


def _intervals(t, lo, hi):
    """1-s intervals (index pairs two keyframes apart) that lie within [lo, hi]."""
    return [(i, i + 2) for i in range(len(t) - 2) if t[i] >= lo - 1e-6 and t[i + 2] <= hi + 1e-6]


def test_every_template_is_present(scenes):
    _, scripts, _ = scenes
    assert sorted(s["template"] for s in scripts.values()) == sorted(TEMPLATE_NAMES)


def test_turns_and_bends_have_their_lateral_meta_action(scenes):
    nusc, scripts, _ = scenes
    seen = set()
    for scene in nusc.scene:
        t, _, yaw, _ = _track(nusc, scene)
        for p in scripts[scene["name"]]["phases"]:
            if p["manoeuvre"] not in ("turn_left", "turn_right", "veer_left", "veer_right"):
                continue
            # Well inside the window (pure pursuit rounds the entry and exit).
            inner = _intervals(t, p["t_start"] + 0.5, p["t_end"] - 0.5)
            assert inner, p
            labels = {_lateral(math.degrees(yaw[j] - yaw[i])) for i, j in inner}
            assert labels == {p["expected"]["lateral"]}, (scene["name"], p, labels)
            total = math.degrees(yaw[np.searchsorted(t, p["t_end"] + 2.0)] - yaw[np.searchsorted(t, p["t_start"] - 2.0)])
            assert total == pytest.approx(p["expected"]["yaw_change_deg"], abs=3.0)
            seen.add(p["expected"]["lateral"])
    assert {"TURN_LEFT", "TURN_RIGHT"} <= seen and seen & {"VEER_LEFT", "VEER_RIGHT"}


def test_longitudinal_phases_have_their_meta_action(scenes):
    nusc, scripts, _ = scenes
    seen = set()
    for scene in nusc.scene:
        t, xy, _, _ = _track(nusc, scene)
        v = _speed(t, xy)
        for p in scripts[scene["name"]]["phases"]:
            exp = p["expected"]
            if p["manoeuvre"] in ("accelerate", "decelerate"):
                labels = [_longitudinal(v[i], v[j]) for i, j in _intervals(t, p["t_start"] + 0.5, p["t_end"] - 0.5)]
                assert labels and set(labels) == {exp["longitudinal"]}, (p, labels)
                seen.add(exp["longitudinal"])
            elif p["manoeuvre"] == "brake_to_stop":
                lo, hi = exp["brake_to_stop_interval"]
                i, j = int(np.argmin(np.abs(t - lo))), int(np.argmin(np.abs(t - hi)))
                assert j - i == 2
                assert _longitudinal(v[i], v[j]) == "BRAKE_TO_STOP"
                # Forward and backward differences agree on it too.
                fwd = np.linalg.norm(xy[j + 1] - xy[j]) / 0.5
                bwd_start = np.linalg.norm(xy[i] - xy[i - 1]) / 0.5
                fwd_start = np.linalg.norm(xy[i + 1] - xy[i]) / 0.5
                assert fwd < 0.1 and min(bwd_start, fwd_start) >= 0.5
                seen.add("BRAKE_TO_STOP")
            elif p["manoeuvre"] == "stand_still":
                k = (t >= p["t_start"] + 0.5) & (t <= p["t_end"] - 0.5)
                assert np.all(v[k] < 0.01)
            elif p["manoeuvre"] == "cruise":
                labels = {_longitudinal(v[i], v[j]) for i, j in _intervals(t, p["t_start"] + 0.5, p["t_end"] - 0.5)}
                assert labels <= {"MAINTAIN"}
    assert seen == {"ACCELERATE", "DECELERATE", "BRAKE_TO_STOP"}


def test_lane_changes_move_one_lane_and_veer(scenes):
    nusc, scripts, _ = scenes
    n = 0
    for scene in nusc.scene:
        t, xy, yaw, _ = _track(nusc, scene)
        for p in scripts[scene["name"]]["phases"]:
            if not p["manoeuvre"].startswith("lane_change"):
                continue
            i = int(np.searchsorted(t, p["t_start"] - 1.0))
            j = int(np.searchsorted(t, p["t_end"] + 1.5))
            h = yaw[i]
            left = np.array([-math.sin(h), math.cos(h)])
            assert float((xy[j] - xy[i]) @ left) == pytest.approx(p["expected"]["lateral_offset_m"], abs=0.5)
            assert abs(math.degrees(yaw[j] - yaw[i])) < 3.0
            lo, hi = p["expected"]["interval"]
            a, b = int(np.argmin(np.abs(t - lo))), int(np.argmin(np.abs(t - hi)))
            side = "LEFT" if p["manoeuvre"].endswith("left") else "RIGHT"
            assert _lateral(math.degrees(yaw[b] - yaw[a])) == f"VEER_{side}" in p["expected"]["lateral_any_of"]
            n += 1
    assert n >= 3


def _overlap(a, b):
    """Separating-axis test of two convex 2-D polygons (4, 2)."""
    for poly in (a, b):
        for k in range(4):
            edge = poly[(k + 1) % 4] - poly[k]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def test_no_agent_overlaps_the_ego_and_the_obstacle_is_ahead(scenes):
    nusc, scripts, _ = scenes
    # The occupancy metric's ego box in the LIDAR_TOP frame: 1.85 m wide, 4.084 m long, centre 0.5 m ahead.
    ego_box = np.array([[-0.925, -1.542], [0.925, -1.542], [0.925, 2.542], [-0.925, 2.542]])
    for scene in nusc.scene:
        _, _, _, toks = _track(nusc, scene)
        for tok in toks:
            s = nusc.get("sample", tok)
            _, boxes, _ = nusc.get_sample_data(s["data"]["LIDAR_TOP"])
            for box in boxes:
                corners = box.bottom_corners()[:2].T
                assert not _overlap(ego_box, corners[[0, 1, 2, 3]]), (scene["name"], box)
        info = scripts[scene["name"]]
        if info["template"] != "brake_to_stop":
            continue
        obstacle = info["notes"]["obstacle"]
        last = nusc.get("sample", scene["last_sample_token"])
        _, boxes, _ = nusc.get_sample_data(last["data"]["LIDAR_TOP"])
        inst = {nusc.get("sample_annotation", b.token)["instance_token"]: b for b in boxes}
        box = inst[obstacle["instance_tokens"][-1]]
        # Straight ahead (x right, y forward), its rear 2-4 m beyond the ego's front.
        assert abs(box.center[0]) < 0.5
        rear = box.center[1] - box.wlh[1] / 2
        front_of_ego = 0.5 + 2.042
        assert 1.8 <= rear - front_of_ego <= 4.2
        assert box.name == "vehicle.car"


def test_density_gives_nuscenes_like_annotation_counts(scenes):
    nusc, _, summary = scenes
    assert summary["annotations_per_keyframe"]["min"] >= 40
    cats = {a["category_name"] for a in nusc.sample_annotation}
    assert {"vehicle.car", "vehicle.truck", "human.pedestrian.adult", "vehicle.bicycle"} <= cats
    sizes = np.array([a["size"] for a in nusc.sample_annotation if a["category_name"] == "vehicle.car"])
    assert sizes.mean(axis=0) == pytest.approx([1.95, 4.62, 1.73], rel=0.05)
