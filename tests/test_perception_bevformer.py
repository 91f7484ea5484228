"""The bevformer perception provider on hand-built poses: transforms, tracker, missing samples, the file format."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from llavida_core import detections as D
from llavida_core.errors import UserError
from llavida_core.perception import select_key_objects
from llavida_plugins.perception_bevformer import BEVFormerOptions, BEVFormerProvider
from llavida_plugins.perception_bevformer.tracker import Frame, track_scene

# The nuScenes LIDAR_TOP mounting: x right, y forward (a -90 deg yaw from the ego frame), plus a small offset.
LIDAR_CALIB = {"translation": [0.94, 0.1, 1.84], "rotation": [math.cos(-math.pi / 4), 0.0, 0.0,
                                                              math.sin(-math.pi / 4)]}


def yaw_quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


class FakeNuScenes:
    """The part of the devkit's NuScenes the provider uses: tables, ``get``, ``sample``, ``scene``."""

    def __init__(self):
        self.tables = {k: {} for k in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor",
                                       "sample_annotation")}
        self.tables["calibrated_sensor"]["cs"] = {"token": "cs", **LIDAR_CALIB}

    @property
    def sample(self):
        return list(self.tables["sample"].values())

    @property
    def scene(self):
        return list(self.tables["scene"].values())

    def get(self, table, token):
        return self.tables[table][token]

    def add_scene(self, name: str, ego_poses: list[tuple[float, float, float]], t0_us: int = 1_000_000):
        """Keyframes every 0.5 s at ego poses (x, y, yaw) in the global frame; returns the sample tokens."""
        tokens = [f"{name}-s{i}" for i in range(len(ego_poses))]
        for i, (tok, (x, y, yaw)) in enumerate(zip(tokens, ego_poses)):
            self.tables["ego_pose"][f"ep-{tok}"] = {"translation": [x, y, 0.0], "rotation": yaw_quat(yaw)}
            self.tables["sample_data"][f"sd-{tok}"] = {"ego_pose_token": f"ep-{tok}", "calibrated_sensor_token": "cs"}
            self.tables["sample"][tok] = {
                "token": tok, "scene_token": name, "timestamp": t0_us + 500_000 * i,
                "prev": tokens[i - 1] if i else "", "next": tokens[i + 1] if i + 1 < len(tokens) else "",
                "data": {"LIDAR_TOP": f"sd-{tok}"}, "anns": []}
        self.tables["scene"][name] = {"token": name, "name": name, "first_sample_token": tokens[0]}
        return tokens

    def add_instance(self, tokens, positions, category="vehicle.car", yaw=0.0, size=(1.9, 4.6, 1.7)):
        """One annotated object over ``tokens`` at global xy ``positions``."""
        ann_tokens = [f"ann-{category}-{len(self.tables['sample_annotation'])}-{i}" for i in range(len(tokens))]
        for i, (tok, ann, (x, y)) in enumerate(zip(tokens, ann_tokens, positions)):
            self.tables["sample_annotation"][ann] = {
                "token": ann, "sample_token": tok, "category_name": category, "translation": [x, y, 1.0],
                "size": list(size), "rotation": yaw_quat(yaw),
                "prev": ann_tokens[i - 1] if i else "", "next": ann_tokens[i + 1] if i + 1 < len(tokens) else ""}
            self.tables["sample"][tok]["anns"].append(ann)


def det(token, x, y, *, vx=0.0, vy=0.0, yaw=0.0, name="car", score=0.8) -> dict:
    return {"sample_token": token, "translation": [x, y, 1.0], "size": [1.9, 4.6, 1.7], "rotation": yaw_quat(yaw),
            "velocity": [vx, vy], "detection_name": name, "detection_score": score, "attribute_name": ""}


def write_submission(path, results: dict) -> str:
    path.write_text(json.dumps({"meta": {"use_camera": True}, "results": results}))
    return str(path)


def provider_for(path, **options) -> BEVFormerProvider:
    provider = BEVFormerProvider()
    return provider.configure(provider.parse_options({"detections": path, **options}))


# ------------------------------------------------------------------ transforms
def lidar_origin_global(x, y, yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    tx, ty = LIDAR_CALIB["translation"][:2]
    return np.array([x + c * tx - s * ty, y + s * tx + c * ty])


def test_detection_at_known_global_pose_lands_at_expected_bev_position_yaw_velocity(tmp_path):
    nusc = FakeNuScenes()
    ego_yaw = math.radians(30.0)
    (tok,) = nusc.add_scene("scene-0103", [(100.0, 200.0, ego_yaw)])
    fwd = np.array([math.cos(ego_yaw), math.sin(ego_yaw)])
    left = np.array([-math.sin(ego_yaw), math.cos(ego_yaw)])
    # 10 m ahead of and 3 m left of the sensor, heading to the ego's left, moving 5 m/s ahead + 1 m/s left.
    p = lidar_origin_global(100.0, 200.0, ego_yaw) + 10.0 * fwd + 3.0 * left
    v = 5.0 * fwd + 1.0 * left
    path = write_submission(tmp_path / "r.json", {tok: [det(tok, *p, vx=v[0], vy=v[1], yaw=ego_yaw + math.pi / 2)]})
    (obj,) = provider_for(path).objects(nusc, tok)
    np.testing.assert_allclose(obj.position_bev, [-3.0, 10.0], atol=1e-9)  # x right, y forward
    np.testing.assert_allclose(obj.velocity_bev, [-1.0, 5.0], atol=1e-9)  # rotated, not translated
    assert obj.yaw_bev == pytest.approx(math.pi / 2)  # facing left = +90 deg (CCW from +y)
    assert obj.cls == "car" and obj.category == "vehicle.car"
    assert obj.future_bev is None and obj.future_mask is None  # the model must forecast detected objects


def test_transform_agrees_with_the_devkit_box_chain(tmp_path):
    from nuscenes.utils.data_classes import Box
    from pyquaternion import Quaternion

    nusc = FakeNuScenes()
    ego = (-512.3, 1044.7, math.radians(-123.0))
    (tok,) = nusc.add_scene("scene-0103", [ego])
    rng = np.random.default_rng(3)
    rows = [det(tok, ego[0] + dx, ego[1] + dy, vx=vx, vy=vy, yaw=yaw)
            for dx, dy, vx, vy, yaw in rng.uniform(-30, 30, (5, 5))]
    objs = provider_for(write_submission(tmp_path / "r.json", {tok: rows}), score_threshold=0.0).objects(nusc, tok)
    by_pos = {tuple(np.round(o.position_bev, 6)): o for o in objs}
    ep, cs = nusc.get("ego_pose", f"ep-{tok}"), LIDAR_CALIB
    for r in rows:
        box = Box(r["translation"], r["size"], Quaternion(r["rotation"]), velocity=(*r["velocity"], 0.0))
        box.translate(-np.array(ep["translation"]))
        box.rotate(Quaternion(ep["rotation"]).inverse)
        box.translate(-np.array(cs["translation"]))
        box.rotate(Quaternion(cs["rotation"]).inverse)
        obj = by_pos[tuple(np.round(box.center[:2], 6))]
        np.testing.assert_allclose(obj.velocity_bev, box.velocity[:2], atol=1e-9)
        heading = box.orientation.rotation_matrix[:2, 0]  # box forward axis in the lidar frame
        assert math.cos(obj.yaw_bev - math.atan2(-heading[0], heading[1])) == pytest.approx(1.0)


# ------------------------------------------------------------------ tracker
def _frames(tracks_xy, names, vel=None, drop=()):
    """tracks_xy: (T, N, 2) global positions; one Frame per t; (t, n) pairs in ``drop`` are not detected."""
    frames = []
    for t in range(tracks_xy.shape[0]):
        dets = []
        for n in range(tracks_xy.shape[1]):
            if (t, n) in drop:
                continue
            v = (0.0, 0.0) if vel is None else tuple(vel[n])
            dets.append(D.Detection(f"s{t}", (*tracks_xy[t, n], 0.0), (1, 1, 1), (1, 0, 0, 0), v, names[n],
                                    0.5 + 0.01 * n))
        frames.append(Frame(f"s{t}", 0.5 * t, dets))
    return frames


def _ids_by_object(result, tracks_xy):
    """object index -> set of track ids it got (objects identified by their nearest true position)."""
    out = {}
    for t in range(tracks_xy.shape[0]):
        for tid, d in result.by_sample[f"s{t}"]:
            n = int(np.argmin(np.linalg.norm(tracks_xy[t] - np.asarray(d.translation_global[:2]), axis=1)))
            out.setdefault(n, set()).add(tid)
    return out


def test_tracker_keeps_identities_of_parallel_noisy_movers():
    rng = np.random.default_rng(0)
    t = np.arange(12)[:, None] * 0.5
    vel = np.array([[10.0, 0.0], [10.0, 0.0], [-8.0, 0.0], [1.2, 0.3]])
    start = np.array([[0.0, 0.0], [5.0, 3.5], [60.0, -3.5], [20.0, 6.0]])
    truth = start[None] + t[..., None] * vel[None]
    noisy = truth + rng.normal(0, 0.3, truth.shape)
    noisy_vel = vel + rng.normal(0, 0.3, vel.shape)
    names = ["car", "car", "truck", "pedestrian"]
    result = track_scene(_frames(noisy, names, noisy_vel), id_prefix="scene-x/")
    ids = _ids_by_object(result, truth)
    assert all(len(v) == 1 for v in ids.values()), ids
    assert len(result.tracks) == 4
    assert sorted(result.tracks) == ["scene-x/0000", "scene-x/0001", "scene-x/0002", "scene-x/0003"]


def test_tracker_bridges_a_missed_keyframe_and_ends_tracks_after_max_age():
    truth = np.array([[[0.0, 0.0], [30.0, 0.0]]] * 10) + np.arange(10)[:, None, None] * np.array([2.5, 0.0])
    vel = [(5.0, 0.0), (5.0, 0.0)]
    # Object 0 is missed once (bridged); object 1 is missed three times in a row (1.5 s > max age 1.0 s).
    drop = {(4, 0), (3, 1), (4, 1), (5, 1)}
    result = track_scene(_frames(truth, ["car", "car"], vel, drop))
    ids = _ids_by_object(result, truth)
    assert len(ids[0]) == 1
    assert len(ids[1]) == 2


def test_tracker_gates_by_class():
    # A car and a pedestrian swap places: nearest-neighbour would swap their ids; class gating must not.
    truth = np.array([[[0.0, 0.0], [0.5, 0.0]], [[0.5, 0.0], [0.0, 0.0]]])
    result = track_scene(_frames(truth, ["car", "pedestrian"]))
    first, second = ({d.detection_name: tid for tid, d in result.by_sample[s]} for s in ("s0", "s1"))
    assert first == second


def test_tracker_is_deterministic_under_input_order():
    rng = np.random.default_rng(1)
    truth = rng.uniform(-40, 40, (6, 15, 2))  # unrelated clutter: any matching is a valid test of order
    frames = _frames(truth, ["car"] * 15)
    a = track_scene(frames)
    for f in frames:
        rng.shuffle(f.detections)
    b = track_scene(frames)
    canon = [sorted((tid, d.translation_global) for tid, d in a.by_sample[f"s{t}"]) for t in range(6)]
    assert canon == [sorted((tid, d.translation_global) for tid, d in b.by_sample[f"s{t}"]) for t in range(6)]


# ------------------------------------------------------------------ provider: histories, score, missing
def test_history_is_the_track_in_the_current_frame_with_a_mask(tmp_path):
    nusc = FakeNuScenes()
    poses = [(100.0 + 4.0 * i, 50.0 + 1.0 * i, 0.2 + 0.05 * i) for i in range(7)]  # ego drives and turns
    tokens = nusc.add_scene("scene-0103", poses)
    v = np.array([3.0, -2.0])
    results = {}
    for i, tok in enumerate(tokens):
        p = np.array([120.0, 40.0]) + 0.5 * i * v
        results[tok] = [] if i == 4 else [det(tok, *p, vx=v[0], vy=v[1])]  # missed at t = 2.0 s
        results[tok].append(det(tok, 90.0, 70.0, name="barrier", score=0.9))  # static
        results[tok].append(det(tok, 130.0, 60.0, name="car", score=0.1))  # below the score threshold
    objs = provider_for(write_submission(tmp_path / "r.json", results)).objects(nusc, tokens[6])
    assert sorted(o.cls for o in objs) == ["barrier", "car"]
    car = next(o for o in objs if o.cls == "car")
    barrier = next(o for o in objs if o.cls == "barrier")
    np.testing.assert_array_equal(car.history_mask, [1, 1, 0, 1])  # -2.0, -1.5, -1.0 (missed), -0.5 s
    # Constant velocity: each history point is the current one minus offset * velocity, all in the current frame.
    for k, off in enumerate((2.0, 1.5, 1.0, 0.5)):
        expected = car.position_bev - off * car.velocity_bev
        np.testing.assert_allclose(car.history_bev[k], expected if k != 2 else [0.0, 0.0], atol=1e-9)
    # A static object seen from a moving ego: its whole history sits where it is now.
    np.testing.assert_array_equal(barrier.history_mask, [1, 1, 1, 1])
    np.testing.assert_allclose(barrier.history_bev, np.tile(barrier.position_bev, (4, 1)), atol=1e-9)
    assert car.track_id.startswith("scene-0103/") and car.track_id != barrier.track_id
    # The same track id on every keyframe where the car is seen.
    provider = provider_for(write_submission(tmp_path / "r.json", results))
    car_ids = {o.track_id for tok in tokens for o in provider.objects(nusc, tok) if o.cls == "car"}
    assert car_ids == {car.track_id}


def test_first_keyframe_has_no_history(tmp_path):
    nusc = FakeNuScenes()
    tokens = nusc.add_scene("scene-0103", [(0.0, 0.0, 0.0)] * 3)
    path = write_submission(tmp_path / "r.json", {t: [det(t, 10.0, 0.0)] for t in tokens})
    (obj,) = provider_for(path).objects(nusc, tokens[0])
    np.testing.assert_array_equal(obj.history_mask, [0, 0, 0, 0])
    np.testing.assert_array_equal(obj.history_bev, np.zeros((4, 2)))


def test_missing_sample_is_an_error_naming_it_unless_allowed(tmp_path):
    nusc = FakeNuScenes()
    tokens = nusc.add_scene("scene-0103", [(0.0, 0.0, 0.0)] * 4)
    path = write_submission(tmp_path / "r.json", {t: [det(t, 10.0, 0.0)] for t in tokens if t != tokens[2]})
    with pytest.raises(UserError, match=rf"r\.json.*{tokens[2]}.*missing"):
        provider_for(path).objects(nusc, tokens[0])
    provider = provider_for(path, allow_missing=True)
    assert provider.objects(nusc, tokens[2]) == []
    (obj,) = provider.objects(nusc, tokens[3])
    np.testing.assert_array_equal(obj.history_mask, [0, 1, 1, 0])  # s0, s1 seen; -0.5 s (s2) missing
    assert provider.missing_tokens == {tokens[2]}
    assert provider.describe()["missing_samples"] == [tokens[2]]


def test_unknown_sample_token_is_an_error_naming_it(tmp_path):
    nusc = FakeNuScenes()
    (tok,) = nusc.add_scene("scene-0103", [(0.0, 0.0, 0.0)])
    path = write_submission(tmp_path / "r.json", {tok: [], "not-a-sample": []})
    with pytest.raises(UserError, match="not-a-sample.*not in the dataset"):
        provider_for(path).objects(nusc, tok)


def test_selection_within_L_of_v_works_on_detected_objects(tmp_path):
    nusc = FakeNuScenes()
    (tok,) = nusc.add_scene("scene-0103", [(0.0, 0.0, 0.0)])
    lx = lidar_origin_global(0.0, 0.0, 0.0)
    rows = [det(tok, lx[0] + d, lx[1], score=0.9) for d in (5.0, 19.0, 25.0, 40.0)]
    objs = provider_for(write_submission(tmp_path / "r.json", {tok: rows})).objects(nusc, tok)
    kept = select_key_objects(objs, speed_mps=4.0, l0=20.0, kappa=1.5)  # L = 26 m
    assert [round(float(o.position_bev[1])) for o in kept] == [5, 19, 25]


def test_provider_is_registered_and_configure_validates(tmp_path):
    from llavida_core.plugins import load_registry

    registry = load_registry()
    provider = registry.perception("bevformer")
    assert isinstance(provider, BEVFormerProvider) and not provider.provides_future
    with pytest.raises(UserError, match=r"^perception bevformer: option score_threshold: "):
        registry.perception("bevformer", {"score_threshold": 2.0})
    with pytest.raises(UserError, match="gates_m.*unknown class 'van'"):
        registry.perception("bevformer", {"gates_m": {"van": 2.0}})
    with pytest.raises(UserError, match="bevformer.*no option 'no_such_option'"):
        registry.perception("bevformer", {"no_such_option": 1})
    with pytest.raises(UserError, match="--detections"):
        provider.objects(FakeNuScenes(), "x")
    path = write_submission(tmp_path / "r.json", {})
    assert registry.perception("bevformer", {"detections": path}).source == \
        f"bevformer:{(tmp_path / 'r.json').resolve()}"
    # NAME:SOURCE gives the file; perception_options go on top of it (an explicit detections wins, as before)
    sourced = registry.perception("bevformer", {"score_threshold": 0.4}, source=path)
    assert (sourced.settings.detections, sourced.settings.score_threshold) == (Path(path), 0.4)
    assert registry.perception("bevformer", {"detections": "o.json"}, source=path).settings.detections == \
        Path("o.json")
    assert registry.get("perception", "bevformer").settings == BEVFormerOptions()  # the registered one untouched


# ------------------------------------------------------------------ the file format
@pytest.mark.parametrize("content, message", [
    ("{not json", "not valid JSON"),
    ('{"meta": {}}', "missing top-level field 'results'"),
    ('{"results": {}}', "missing top-level field 'meta'"),
    ('{"meta": {}, "results": []}', "'results' must be an object"),
    ('{"meta": {}, "results": {"t": {}}}', r"results\['t'\] must be a list"),
])
def test_malformed_files_name_the_file_and_field(tmp_path, content, message):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(UserError, match=rf"bad\.json.*{message}"):
        D.load_submission(path)


@pytest.mark.parametrize("field, value, message", [
    ("translation", None, "missing field 'translation'"),
    ("translation", [1.0, 2.0], r"translation: expected a list of 3"),
    ("size", [1, "a", 2], "size: expected numbers"),
    ("rotation", [1.0, 1.0, 0.0, 0.0], "rotation: not a unit quaternion"),
    ("detection_name", "van", "detection_name: unknown class 'van'"),
    ("detection_score", "high", "detection_score: expected a finite number"),
    ("sample_token", "other", "sample_token: 'other' is listed under sample 't'"),
])
def test_bad_detection_fields_are_named(tmp_path, field, value, message):
    row = det("t", 1.0, 2.0)
    if value is None:
        del row[field]
    else:
        row[field] = value
    path = write_submission(tmp_path / "bad.json", {"t": [row]})
    with pytest.raises(UserError, match=rf"bad\.json: results\['t'\]\[0\].*{message}"):
        D.load_submission(path)


def test_nan_velocity_reads_as_zero_and_missing_file_is_named(tmp_path):
    row = det("t", 1.0, 2.0)
    row["velocity"] = [float("nan"), float("nan")]
    sub = D.load_submission(write_submission(tmp_path / "r.json", {"t": [row]}))
    assert sub.results["t"][0].velocity_global == (0.0, 0.0)
    with pytest.raises(UserError, match="detections file not found: .*nope.json"):
        D.load_submission(tmp_path / "nope.json")


def test_submission_round_trip(tmp_path):
    rows = [det("t", 1.0, 2.0, vx=0.5, name="bus", score=0.4)]
    sub = D.load_submission(write_submission(tmp_path / "r.json", {"t": rows}))
    assert D.submission_to_json(sub.results, sub.meta)["results"] == {"t": rows}


# ------------------------------------------------------------------ perception check
class FakeReader:
    """What `perception check` uses of the builder's NuScenesReader."""

    def __init__(self, nusc, version="v1.0-mini"):
        self.nusc, self.version = nusc, version

    def scene_splits(self):
        val = {"scene-0103", "scene-0916"}  # the devkit's mini_val
        return {"train": [s for s in self.nusc.scene if s["name"] not in val],
                "val": [s for s in self.nusc.scene if s["name"] in val]}


def _checked_world():
    """Two scenes (one per split) with annotated objects; GT copied exactly into a submission."""
    nusc = FakeNuScenes()
    val = nusc.add_scene("scene-0103", [(float(i), 0.0, 0.0) for i in range(5)])
    train = nusc.add_scene("scene-0061", [(500.0 + i, 0.0, 0.0) for i in range(3)], t0_us=9_000_000)
    for tokens, base in ((val, 0.0), (train, 500.0)):
        for k, cat in enumerate(("vehicle.car", "human.pedestrian.adult", "movable_object.barrier")):
            nusc.add_instance(tokens, [(base + 10.0 + 5.0 * k + 0.5 * i, 4.0) for i in range(len(tokens))], cat)
        nusc.add_instance(tokens, [(base, 30.0)] * len(tokens), "static_object.bicycle_rack")  # not a class
    results = {}
    for tok in val + train:
        results[tok] = []
        for ann_token in nusc.get("sample", tok)["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            cls = D.category_to_detection_name(ann["category_name"])
            if cls:
                results[tok].append(det(tok, *ann["translation"][:2], name=cls, score=0.9))
    return nusc, val, train, results


def test_check_precision_recall_coverage_and_histogram(tmp_path):
    from llavida_core.perception_check import check_report

    nusc, val, _train, results = _checked_world()
    results[val[0]] = results[val[0]][1:]  # one miss (recall 14/15)
    results[val[1]][0]["translation"][0] += 1.9  # still within 2 m
    results[val[2]][0]["translation"][0] += 2.1  # outside 2 m: a miss and a false positive
    results[val[3]][1]["detection_name"] = "bicycle"  # class confusion: a miss and a false positive
    results[val[4]].append(det(val[4], 300.0, 300.0, score=0.35))  # a false positive far away
    results[val[4]].append(det(val[4], 10.0, 4.0, score=0.1))  # below --min-score: histogram only
    sub = D.load_submission(write_submission(tmp_path / "r.json", results))
    rep = check_report(FakeReader(nusc), sub, "val", allow_missing=False, min_score=0.3)
    assert (rep["samples"], rep["missing"], rep["covered"], rep["extra_samples"]) == (5, 0, 5, 3)
    assert rep["gt_objects"] == 15 and rep["detections"] == 15
    # 15 GT - the miss - the 2.1 m shift - the confusion; the far detection matches nothing.
    assert rep["true_positives"] == 12
    assert rep["recall"] == pytest.approx(12 / 15) and rep["precision"] == pytest.approx(12 / 15)
    assert rep["match_radius_m"] == 2.0
    assert rep["score_histogram"]["0.9-1.0"] == 14 and rep["score_histogram"]["0.3-0.4"] == 1
    assert rep["score_histogram"]["0.1-0.2"] == 1 and sum(rep["score_histogram"].values()) == 16


def test_check_missing_samples_error_or_count(tmp_path):
    from llavida_core.perception_check import check_report

    nusc, val, train, results = _checked_world()
    del results[val[3]]
    del results[train[0]]  # outside the checked split: not missing
    sub = D.load_submission(write_submission(tmp_path / "r.json", results))
    with pytest.raises(UserError, match=rf"r\.json: sample '{val[3]}' of split val is missing"):
        check_report(FakeReader(nusc), sub, "val", allow_missing=False, min_score=0.3)
    rep = check_report(FakeReader(nusc), sub, "val", allow_missing=True, min_score=0.3)
    assert rep["missing"] == 1 and rep["missing_tokens"] == [val[3]] and rep["covered"] == 4
    assert rep["precision"] == 1.0 and rep["recall"] == 1.0  # missing samples are coverage, not misses
    assert check_report(FakeReader(nusc), sub, "all", allow_missing=True, min_score=0.3)["missing"] == 2


def test_check_cli_exit_codes_and_json(tmp_path, monkeypatch, capsys):
    from llavida_core import cli
    from llavida_core.commands import perception_cmd

    nusc, val, _train, results = _checked_world()
    del results[val[2]]
    path = write_submission(tmp_path / "r.json", results)
    monkeypatch.setattr(perception_cmd, "load_reader", lambda dataroot, version: FakeReader(nusc, version))
    args = ["perception", "check", "--detections", path, "--dataroot", str(tmp_path)]
    with pytest.raises(SystemExit) as exc:
        cli.main(args)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and val[2] in err and len(err.strip().splitlines()) == 1
    with pytest.raises(SystemExit) as exc:
        cli.main([*args, "--allow-missing", "--json"])
    assert exc.value.code == 0
    rep = json.loads(capsys.readouterr().out)
    assert {"samples", "missing", "score_histogram", "precision", "recall", "match_radius_m"} <= set(rep)
    assert rep["missing"] == 1 and rep["precision"] == 1.0
    with pytest.raises(SystemExit) as exc:
        cli.main([*args, "--allow-missing"])
    out = capsys.readouterr().out
    assert "1 missing" in out and "precision 1.000  recall 1.000" in out and "0.9-1.0" in out
