"""The synthetic nuScenes set loads in the real devkit, with consistent tables, rig, CAN bus and images."""

import json
import math

import numpy as np
import pytest
from PIL import Image

from llavida_core.data.synth import SCRIPTS_FILE, scene_names, synthesize
from llavida_core.data.synth.tables import TABLE_NAMES

VERSION = "v1.0-mini"


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    summary = synthesize(root, scenes=3, version=VERSION, seed=3, density=12)
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version=VERSION, dataroot=str(root), verbose=False)
    scripts = json.loads((root / VERSION / SCRIPTS_FILE).read_text())
    return root, summary, nusc, scripts


def _yaw(q):
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def test_all_tables_and_files_exist(synth):
    root, summary, nusc, _ = synth
    for name in TABLE_NAMES:
        assert (root / VERSION / f"{name}.json").is_file()
    assert len(nusc.scene) == 3 and len(nusc.sample) == 120
    for rec in nusc.sample_data:
        assert (root / rec["filename"]).is_file(), rec["filename"]
    for rec in nusc.map:
        assert (root / rec["filename"]).is_file()
    logs = {t for m in nusc.map for t in m["log_tokens"]}
    assert logs == {log["token"] for log in nusc.log}
    assert summary["tables"]["sample_annotation"] == len(nusc.sample_annotation)
    # Small files: the 3-scene default set stays a few MB.
    assert summary["bytes"] < 8e6


def test_scene_names_come_from_the_official_splits():
    from nuscenes.utils.splits import create_splits_scenes

    splits = create_splits_scenes(verbose=False)
    for n in range(1, 11):
        pairs = scene_names(VERSION, n)
        assert len({name for name, _ in pairs}) == n
        for name, split in pairs:
            assert name in splits["mini_" + split]
        assert (n >= 2) == any(split == "val" for _, split in pairs)
    assert sorted(name for name, _ in scene_names(VERSION, 10)) == sorted(splits["mini_train"] + splits["mini_val"])
    pairs = scene_names("v1.0-trainval", 300)
    blacklist = {161, 162, 163, 164, 165, 166, 167, 168, 170, 171, 172, 173, 174, 175, 176, 309, 419}
    assert not blacklist & {int(name[-4:]) for name, _ in pairs}
    n_val = sum(split == "val" for _, split in pairs)
    assert 40 <= n_val <= 65
    for name, split in pairs:
        assert name in splits[split]


def test_linked_lists_are_consistent(synth):
    _, _, nusc, _ = synth
    for scene in nusc.scene:
        tok, n = scene["first_sample_token"], 0
        prev, times = "", []
        while tok:
            s = nusc.get("sample", tok)
            assert s["prev"] == prev and s["scene_token"] == scene["token"]
            times.append(s["timestamp"])
            prev, tok, n = tok, s["next"], n + 1
        assert n == scene["nbr_samples"] == 40 and prev == scene["last_sample_token"]
        assert set(np.diff(times)) == {500000}
    for inst in nusc.instance:
        tok, n, last = inst["first_annotation_token"], 0, None
        samples = []
        while tok:
            ann = nusc.get("sample_annotation", tok)
            assert ann["instance_token"] == inst["token"]
            samples.append(nusc.get("sample", ann["sample_token"])["timestamp"])
            last, tok, n = tok, ann["next"], n + 1
        assert n == inst["nbr_annotations"] and last == inst["last_annotation_token"]
        assert all(d == 500000 for d in np.diff(samples))  # no gaps inside an instance
    for sd in nusc.sample_data:
        if sd["next"]:
            nxt = nusc.get("sample_data", sd["next"])
            assert nxt["prev"] == sd["token"] and nxt["channel"] == sd["channel"]


def test_sample_lookups_and_box_velocity(synth):
    _, _, nusc, _ = synth
    sample = nusc.sample[20]
    assert sorted(sample["data"]) == sorted(["CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK",
                                             "CAM_BACK_LEFT", "CAM_BACK_RIGHT", "LIDAR_TOP"])
    assert len(sample["anns"]) >= 6
    _, boxes, K = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
    assert K is None and len(boxes) == len(sample["anns"])
    for box in boxes:  # annotation range 50 m around the ego
        assert np.hypot(*box.center[:2]) < 52.0
    _, cam_boxes, K = nusc.get_sample_data(sample["data"]["CAM_FRONT"])
    assert K.shape == (3, 3) and 0 < len(cam_boxes) < len(boxes)
    moving = 0
    for tok in sample["anns"]:
        ann = nusc.get("sample_annotation", tok)
        v = nusc.box_velocity(tok)
        if ann["prev"] or ann["next"]:
            assert np.isfinite(v).all() and np.linalg.norm(v) < 20.0
            moving += np.linalg.norm(v[:2]) > 1.0
        assert len(ann["size"]) == 3 and ann["translation"][2] == pytest.approx(ann["size"][2] / 2, abs=1e-3)
    assert moving >= 1


def test_rig_matches_nuscenes(synth):
    _, _, nusc, _ = synth
    sample = nusc.sample[0]
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    assert cs["translation"] == pytest.approx([0.943713, 0.0, 1.84023])
    from pyquaternion import Quaternion

    lidar = Quaternion(cs["rotation"]).rotation_matrix
    # Lidar x is the ego's -y (right), lidar y the ego's x (forward).
    assert lidar[:, 0] == pytest.approx([0, -1, 0], abs=1e-6)
    assert lidar[:, 1] == pytest.approx([1, 0, 0], abs=1e-6)
    yaws = {"CAM_FRONT": 0, "CAM_FRONT_LEFT": 55, "CAM_FRONT_RIGHT": -55, "CAM_BACK": 180,
            "CAM_BACK_LEFT": 110, "CAM_BACK_RIGHT": -110}
    for channel, yaw in yaws.items():
        sd = nusc.get("sample_data", sample["data"][channel])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        R = Quaternion(cs["rotation"]).rotation_matrix
        optical = R[:, 2]  # camera z in the ego frame
        assert math.degrees(math.atan2(optical[1], optical[0])) == pytest.approx(yaw, abs=1e-4) or abs(yaw) == 180
        assert R[:, 1] == pytest.approx([0, 0, -1], abs=1e-6)  # camera y points down
        K = np.array(cs["camera_intrinsic"])
        # nuScenes' focal lengths (pixels at 1600 x 900), scaled to the image width; square pixels.
        fx_full = {"CAM_FRONT": 1266.4, "CAM_BACK": 809.2}.get(channel, 1266.0)
        assert K[0, 0] * 1600 / sd["width"] == pytest.approx(fx_full, abs=10.0)
        assert K[1, 1] == pytest.approx(K[0, 0]) and K[0, 2] == pytest.approx(sd["width"] / 2, rel=0.05)
        assert Image.open(nusc.get_sample_data_path(sd["token"])).size == (sd["width"], sd["height"])


def test_annotated_agents_appear_in_the_images(synth):
    """A box that projects into CAM_FRONT changes the pixels there (the images show the agents)."""
    _, _, nusc, _ = synth
    from nuscenes.utils.geometry_utils import view_points

    checked = 0
    for sample in nusc.sample[::7]:
        path, boxes, K = nusc.get_sample_data(sample["data"]["CAM_FRONT"])
        img = np.asarray(Image.open(path).convert("RGB")).astype(int)
        for box in boxes:
            if box.center[2] > 40 or box.center[2] < 3:
                continue
            u, v = view_points(box.center[:, None], K, normalize=True)[:2, 0]
            if 2 <= u < img.shape[1] - 2 and 2 <= v < img.shape[0] - 2:
                pixel = img[int(v), int(u)]
                # Neither sky nor asphalt grey at the box centre (unless a nearer box covers it).
                assert np.abs(pixel - [150, 180, 215]).sum() > 30
                checked += 1
    assert checked >= 3


def test_lidar_file_holds_the_annotated_points(synth):
    _, _, nusc, _ = synth
    from nuscenes.utils.data_classes import LidarPointCloud
    from nuscenes.utils.geometry_utils import points_in_box

    sample = nusc.sample[45]
    path, boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
    pc = LidarPointCloud.from_file(path)
    for box in boxes:
        ann = nusc.get("sample_annotation", box.token)
        inside = points_in_box(box, pc.points[:3], wlh_factor=1.001).sum()
        assert inside >= ann["num_lidar_pts"]


def test_can_bus_loads_and_agrees_with_the_poses(synth):
    root, _, nusc, _ = synth
    from nuscenes.can_bus.can_bus_api import NuScenesCanBus

    can = NuScenesCanBus(dataroot=str(root))
    for scene in nusc.scene:
        pose = can.get_messages(scene["name"], "pose")
        monitor = can.get_messages(scene["name"], "vehicle_monitor")
        route, poses = can.get_pose_and_route(scene["name"], print_warnings=False)
        assert len(pose) > 1000 and len(monitor) >= 40
        assert {"utime", "pos", "orientation", "vel", "accel", "rotation_rate"} <= set(pose[0])
        assert {"utime", "vehicle_speed", "steering", "yaw_rate"} <= set(monitor[0])
        utimes = np.array([m["utime"] for m in pose])
        assert np.all(np.diff(utimes) == 20000)
        # Positions and speeds agree with the keyframes' ego poses.
        sample = nusc.get("sample", scene["first_sample_token"])
        ego = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
        i = int(np.argmin(np.abs(utimes - sample["timestamp"])))
        assert pose[i]["pos"][:2] == pytest.approx(ego["translation"][:2], abs=1e-3)
        speed = np.array([m["vel"][0] for m in pose])
        xy = np.array([m["pos"][:2] for m in pose])
        finite = np.linalg.norm(np.diff(xy, axis=0), axis=1) / 0.02
        assert np.abs(finite - (speed[1:] + speed[:-1]) / 2).max() < 0.05
        vm_speed = np.array([m["vehicle_speed"] for m in monitor]) / 3.6
        vm_t = np.array([m["utime"] for m in monitor])
        assert np.abs(vm_speed - np.interp(vm_t, utimes, speed)).max() < 0.01
        # The baseline route runs along the poses (the devkit's 5 m misalignment rule).
        from scipy.spatial.distance import cdist

        assert cdist(poses, route).min(axis=1).max() < 5.0


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path):
    import hashlib

    def digest(root):
        h = hashlib.sha256()
        for p in sorted(root.rglob("*")):
            if p.is_file():
                h.update(str(p.relative_to(root)).encode())
                h.update(p.read_bytes())
        return h.hexdigest()

    kwargs = {"scenes": 2, "version": VERSION, "density": 6, "image_size": (64, 36)}
    synthesize(tmp_path / "a", seed=1, **kwargs)
    synthesize(tmp_path / "b", seed=1, **kwargs)
    synthesize(tmp_path / "c", seed=2, **kwargs)
    assert digest(tmp_path / "a") == digest(tmp_path / "b")
    assert digest(tmp_path / "a") != digest(tmp_path / "c")
    # A rerun into the same root replaces the set and leaves no staging folder behind.
    synthesize(tmp_path / "a", seed=1, **kwargs)
    assert digest(tmp_path / "a") == digest(tmp_path / "b")
    assert not list((tmp_path / "a").glob(".*"))


def test_render_front_draws_the_front_camera_only(tmp_path):
    """Other cameras get one blank image each; the front images and every table are the full render's."""
    kwargs = {"scenes": 2, "version": VERSION, "density": 6, "image_size": (64, 36), "seed": 1}
    synthesize(tmp_path / "all", **kwargs)
    synthesize(tmp_path / "front", render_cameras=("CAM_FRONT",), **kwargs)
    full = sorted(p.relative_to(tmp_path / "all") for p in (tmp_path / "all" / "samples").rglob("*.jpg"))
    assert full == sorted(p.relative_to(tmp_path / "front") for p in (tmp_path / "front" / "samples").rglob("*.jpg"))
    for rel in full:
        drawn, got = (tmp_path / "all" / rel).read_bytes(), (tmp_path / "front" / rel).read_bytes()
        if "CAM_FRONT__" in rel.name:
            assert drawn == got
        else:
            assert Image.open(tmp_path / "front" / rel).size == (64, 36)
            assert got != drawn
    blanks = {(tmp_path / "front" / r).read_bytes() for r in full if "CAM_FRONT__" not in r.name}
    assert len(blanks) == 1
    for table in TABLE_NAMES:
        assert (tmp_path / "all" / VERSION / f"{table}.json").read_bytes() == \
            (tmp_path / "front" / VERSION / f"{table}.json").read_bytes()
    with pytest.raises(Exception, match="unknown camera 'CAM_TOP'"):
        synthesize(tmp_path / "bad", render_cameras=("CAM_TOP",), **kwargs)
