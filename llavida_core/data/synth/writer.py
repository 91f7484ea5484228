"""Turn a scripted :class:`Scene` into nuScenes table records, sensor files and CAN-bus messages."""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np

from llavida_core.data.synth import canbus, images, rig
from llavida_core.data.synth.scenario import ANNOTATION_RANGE_M, KEYFRAME_DT, N_KEYFRAMES, Scene
from llavida_core.data.synth.tables import (
    LOCATIONS,
    TableWriter,
    attribute_token,
    category_token,
    sensor_token,
    token,
)

VEHICLE_KINDS = ("parked", "traffic", "oncoming", "lead", "obstacle")
VERSION_INDEX = {"v1.0-mini": 0, "v1.0-trainval": 1}


@dataclass
class Options:
    version: str
    seed: int
    density: int
    width: int
    height: int
    images: bool
    jpeg_quality: int
    render_cameras: tuple[str, ...] | None = None  # None: every camera; the others get a blank image


def blank_jpeg(width: int, height: int, quality: int) -> bytes:
    """The image an unrendered camera gets: sky above, ground below the horizon (a valid JPEG)."""
    from PIL import Image, ImageDraw

    img = Image.new("RGB", (width, height), images.SKY)
    ImageDraw.Draw(img).rectangle([0, height // 2, width, height], fill=images.GROUND)
    return images.jpeg_bytes(img, quality)


def _r(v, nd=4) -> float:
    return round(float(v), nd)


def _quat(yaw: float) -> list[float]:
    return [_r(q, 8) for q in rig.yaw_quaternion(yaw)]


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def scene_start_us(name: str, opts: Options) -> int:
    """Timestamp of the first keyframe: unique per (scene number) within one seed and version."""
    number = int(name[-4:])
    day = (opts.seed * 7919 + VERSION_INDEX[opts.version] * 104729) % 200
    seconds = 1530500000 + day * 86400 + number * 3600 + (number * 37) % 1200
    return seconds * 1_000_000 + (number * 7919) % 1_000_000


def log_record(name: str, opts: Options, t0_us: int, tok: str) -> dict:
    number = int(name[-4:])
    location = LOCATIONS[(number + opts.seed) % len(LOCATIONS)]
    boston = location.startswith("boston")
    tz = timezone(timedelta(hours=-4 if boston else 8))
    when = datetime.fromtimestamp(t0_us / 1e6, tz) - timedelta(seconds=60)
    vehicle = "n008" if boston else "n015"
    logfile = f"{vehicle}-{when:%Y-%m-%d-%H-%M-%S}{'-0400' if boston else '+0800'}"
    return {"token": tok, "logfile": logfile, "vehicle": vehicle, "date_captured": f"{when:%Y-%m-%d}",
            "location": location}


def _attributes(agent, speed: float) -> list[str]:
    if agent.category.startswith("human."):
        return [attribute_token("pedestrian.moving" if speed > 0.2 else "pedestrian.standing")]
    if agent.category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return [attribute_token("cycle.with_rider" if agent.kind != "static" else "cycle.without_rider")]
    if agent.category.startswith("vehicle."):
        if speed > 0.3:
            return [attribute_token("vehicle.moving")]
        return [attribute_token("vehicle.parked" if agent.kind == "parked" else "vehicle.stopped")]
    return []


@dataclass
class _Rig:
    """The scene car's calibrated sensors (one record per channel and scene, as in nuScenes)."""

    cs_tok: dict
    cams: dict
    cam_rot: dict
    cam_K: dict
    lidar_rot: np.ndarray


def _write_calibration(tables: TableWriter, base: tuple, opts: Options, channels) -> _Rig:
    cs_tok = {c: token(*base, "calibrated_sensor", c) for c in channels}
    cams = {c.channel: c for c in rig.CAMERAS}
    cam_rot = {c: rig.camera_rotation(cams[c]) for c in rig.CAMERA_CHANNELS}
    cam_K = {c: rig.intrinsics(cams[c], opts.width, opts.height) for c in rig.CAMERA_CHANNELS}
    for c in rig.CAMERA_CHANNELS:
        tables.add("calibrated_sensor", {
            "token": cs_tok[c], "sensor_token": sensor_token(c), "translation": list(cams[c].translation),
            "rotation": [_r(q, 8) for q in rig.matrix_to_quaternion(cam_rot[c])],
            "camera_intrinsic": np.round(cam_K[c], 4).tolist()})
    lidar_rot = rig.lidar_rotation()
    tables.add("calibrated_sensor", {
        "token": cs_tok[rig.LIDAR_CHANNEL], "sensor_token": sensor_token(rig.LIDAR_CHANNEL),
        "translation": list(rig.LIDAR_TRANSLATION),
        "rotation": [_r(q, 8) for q in rig.matrix_to_quaternion(lidar_rot)], "camera_intrinsic": []})
    return _Rig(cs_tok, cams, cam_rot, cam_K, lidar_rot)


def _agent_states(scene: Scene, kf_idx: list[int]) -> list[tuple]:
    """(x, y, yaw, speed, valid, distance to the ego) of every agent at the keyframes (their 10 Hz grid holds
    every 5th state on a keyframe)."""
    step = round(KEYFRAME_DT / 0.1)
    ego = scene.ego
    ego_xy = np.stack([ego.x[kf_idx], ego.y[kf_idx]], axis=1)
    out = []
    for a in scene.agents:
        s_k, d_k = a.s[::step][:N_KEYFRAMES], a.d[::step][:N_KEYFRAMES]
        x, y, h = scene.road.pose(s_k, d_k)
        speed = np.abs(np.gradient(a.s, 0.1))[::step][:N_KEYFRAMES] * np.abs(
            1.0 - scene.road.curvature_at(s_k) * d_k)
        valid = (a.s[::step][:N_KEYFRAMES] > scene.road.s0 + 1) & (s_k < scene.road.s_max - 1)
        dist = np.hypot(x - ego_xy[:, 0], y - ego_xy[:, 1])
        out.append((x, y, h + a.yaw_offset, speed, valid, dist))
    return out


def _runs(inside) -> list[tuple[int, int]]:
    """(first, last) keyframe of each contiguous run of True."""
    runs, k = [], 0
    while k < N_KEYFRAMES:
        if inside[k]:
            j = k
            while j + 1 < N_KEYFRAMES and inside[j + 1]:
                j += 1
            runs.append((k, j))
            k = j + 1
        else:
            k += 1
    return runs


def _lidar_counts(agent, lidar_dist: float, rng) -> tuple[int, str, int]:
    """(lidar points, visibility token, radar points) of one annotation (draws one random number)."""
    w, _, h = agent.size
    n_pts = int(min(150, round(400.0 * w * h / max(lidar_dist, 2.0) ** 2)))
    if lidar_dist < 45.0:
        n_pts = max(1, n_pts)
    if rng.random() < 0.03:
        n_pts = 0  # occluded
    vis = "4" if lidar_dist < 20 else "3" if lidar_dist < 30 else "2" if lidar_dist < 40 else "1"
    if n_pts == 0:
        vis = "1"
    radar = int(max(0.0, 10.0 - lidar_dist / 4.0)) if agent.category.startswith("vehicle.") else 0
    return n_pts, vis, radar


def _write_annotations(tables: TableWriter, scene: Scene, base: tuple, sample_tok: list[str], agent_state,
                       rng) -> tuple[list[list], dict[str, list[str]], int]:
    """Annotations: contiguous runs of keyframes within range make one instance each. Returns the
    (agent index, lidar points) per keyframe, the instance tokens per agent key, the annotation count."""
    ann_by_k: list[list] = [[] for _ in range(N_KEYFRAMES)]
    instance_of_agent: dict[str, list[str]] = {}
    n_ann = 0
    for ai, a in enumerate(scene.agents):
        x, y, yaw, speed, valid, dist = agent_state[ai]
        for ri, (k0, k1) in enumerate(_runs(valid & (dist <= ANNOTATION_RANGE_M))):
            inst_tok = token(*base, "instance", a.key, ri)
            ann_toks = [token(*base, "ann", a.key, k) for k in range(k0, k1 + 1)]
            tables.add("instance", {"token": inst_tok, "category_token": category_token(a.category),
                                    "nbr_annotations": len(ann_toks), "first_annotation_token": ann_toks[0],
                                    "last_annotation_token": ann_toks[-1]})
            instance_of_agent.setdefault(a.key, []).append(inst_tok)
            for i, k in enumerate(range(k0, k1 + 1)):
                w, l, h = a.size
                n_pts, vis, radar = _lidar_counts(a, float(dist[k]), rng)
                tables.add("sample_annotation", {
                    "token": ann_toks[i], "sample_token": sample_tok[k], "instance_token": inst_tok,
                    "visibility_token": vis, "attribute_tokens": _attributes(a, float(speed[k])),
                    "translation": [_r(x[k]), _r(y[k]), _r(h / 2, 3)], "size": [w, l, h],
                    "rotation": _quat(float(yaw[k])),
                    "prev": ann_toks[i - 1] if i > 0 else "",
                    "next": ann_toks[i + 1] if i + 1 < len(ann_toks) else "",
                    "num_lidar_pts": n_pts, "num_radar_pts": radar})
                ann_by_k[k].append((ai, n_pts))
                n_ann += 1
    return ann_by_k, instance_of_agent, n_ann


@dataclass
class _Frame:
    """What the renderers need at one keyframe: the ego pose, agent boxes and nearby road."""

    ego_t: np.ndarray
    ego_R: np.ndarray
    boxes: list
    road_quads: np.ndarray | None = None
    road_colors: list | None = None
    ground: np.ndarray | None = None


def _frame(scene: Scene, agent_state, mesh, e: int, k: int, render: bool) -> _Frame:
    ego = scene.ego
    frame = _Frame(np.array([ego.x[e], ego.y[e], 0.0]), _rot_z(float(ego.yaw[e])), [])
    if not render:
        return frame
    for ai, a in enumerate(scene.agents):
        x, y, yaw, _, valid, dist = agent_state[ai]
        if valid[k] and dist[k] < images.DRAW_RANGE_M:
            corners = images.box_corners((x[k], y[k], a.size[2] / 2), a.size, float(yaw[k]))
            frame.boxes.append((corners, float(yaw[k]), a.color))
    near = np.abs(mesh.centres - ego.s[e]) < 110.0
    frame.road_quads = mesh.quads[near]
    frame.road_colors = [mesh.colors[i] for i in np.flatnonzero(near)]
    t = frame.ego_t
    frame.ground = np.array([[t[0] + dx, t[1] + dy, 0.0] for dx, dy in ((-300, -300), (300, -300), (300, 300),
                                                                        (-300, 300))])
    return frame


def _lidar_bytes(scene: Scene, agent_state, sensors: _Rig, frame: _Frame, annotated: list, k: int, rng) -> bytes:
    R = frame.ego_R @ sensors.lidar_rot
    t = frame.ego_t + frame.ego_R @ np.array(rig.LIDAR_TRANSLATION)
    boxes_l, counts = [], []
    for ai, n_pts in annotated:
        x, y, yaw, _, _, _ = agent_state[ai]
        a = scene.agents[ai]
        corners = images.box_corners((x[k], y[k], a.size[2] / 2), a.size, float(yaw[k]))
        boxes_l.append((corners - t) @ R)
        counts.append(n_pts)
    return images.lidar_points(boxes_l, counts, rng).tobytes()


def _camera_bytes(c: str, opts: Options, sensors: _Rig, frame: _Frame, blank: list) -> bytes:
    """One camera's JPEG: rendered, or blank when ``render_cameras`` leaves it out (made once, in ``blank``)."""
    if opts.render_cameras is not None and c not in opts.render_cameras:
        if not blank:
            blank.append(blank_jpeg(opts.width, opts.height, opts.jpeg_quality))
        return blank[0]
    R = frame.ego_R @ sensors.cam_rot[c]
    t = frame.ego_t + frame.ego_R @ np.array(sensors.cams[c].translation)
    img = images.render_camera(R, t, sensors.cam_K[c], opts.width, opts.height, frame.ground, frame.road_quads,
                               frame.road_colors, frame.boxes)
    return images.jpeg_bytes(img, opts.jpeg_quality)


def _write_sensor_data(tables: TableWriter, scene: Scene, base: tuple, opts: Options, stage: Path, ctx: dict,
                       sensors: _Rig, agent_state, ann_by_k, rng) -> None:
    """Sensor data: keyframes only; each sample_data has its own ego_pose, as in nuScenes."""
    channels = rig.CAMERA_CHANNELS + (rig.LIDAR_CHANNEL,)
    ego, kf_idx, stamps, sample_tok = scene.ego, ctx["kf_idx"], ctx["stamps"], ctx["sample_tok"]
    mesh, blank = None, []
    if opts.images:
        mesh = images.RoadMesh(scene.road, float(ego.s.min()) - 110.0, float(ego.s.max()) + 110.0,
                               scene.script.turns)
        for c in channels:
            (stage / "samples" / c).mkdir(parents=True, exist_ok=True)
    for k in range(N_KEYFRAMES):
        e = kf_idx[k]
        ego_rec = {"translation": [_r(ego.x[e]), _r(ego.y[e]), 0.0], "rotation": _quat(float(ego.yaw[e])),
                   "timestamp": stamps[k]}
        frame = _frame(scene, agent_state, mesh, e, k, opts.images)
        for c in channels:
            is_cam = c != rig.LIDAR_CHANNEL
            sd_tok = token(*base, "sample_data", c, k)
            ep_tok = token(*base, "ego_pose", c, k)
            tables.add("ego_pose", {"token": ep_tok, **ego_rec})
            filename = f"samples/{c}/{ctx['logfile']}__{c}__{stamps[k]}.{'jpg' if is_cam else 'pcd.bin'}"
            tables.add("sample_data", {
                "token": sd_tok, "sample_token": sample_tok[k], "ego_pose_token": ep_tok,
                "calibrated_sensor_token": sensors.cs_tok[c], "timestamp": stamps[k],
                "fileformat": "jpg" if is_cam else "pcd", "is_key_frame": True,
                "height": opts.height if is_cam else 0, "width": opts.width if is_cam else 0,
                "filename": filename,
                "prev": token(*base, "sample_data", c, k - 1) if k > 0 else "",
                "next": token(*base, "sample_data", c, k + 1) if k + 1 < N_KEYFRAMES else ""})
            if not opts.images:
                continue
            data = _camera_bytes(c, opts, sensors, frame, blank) if is_cam else \
                _lidar_bytes(scene, agent_state, sensors, frame, ann_by_k[k], k, rng)
            (stage / filename).write_bytes(data)


def _scene_entry(scene: Scene, split: str, scene_tok: str, log: dict, t0_us: int, stamps: list[int],
                 ann_by_k, instance_of_agent: dict, n_ann: int) -> dict:
    """The scene's entry for the scripts file (what the tests check the built dataset against)."""
    notes = {}
    for what, note in scene.notes.items():
        note = dict(note)
        note["instance_tokens"] = instance_of_agent.get(note.pop("agent"), [])
        notes[what] = note
    per_kf = [len(x) for x in ann_by_k]
    return {
        "split": split, "token": scene_tok, "template": scene.template, "log_token": log["token"],
        "location": log["location"], "first_timestamp": stamps[0],
        "phases": [{"manoeuvre": p.manoeuvre, "axis": p.axis, "t_start": _r(p.t_start, 3), "t_end": _r(p.t_end, 3),
                    "utime_start": t0_us + round(p.t_start * 1e6),
                    "utime_end": t0_us + round(p.t_end * 1e6), "expected": p.expected}
                   for p in scene.phases],
        "agents": len(scene.agents), "instances": sum(len(v) for v in instance_of_agent.values()),
        "annotations": n_ann,
        "annotations_per_keyframe": {"min": min(per_kf), "mean": _r(sum(per_kf) / len(per_kf), 2),
                                     "max": max(per_kf)},
        "notes": notes,
    }


def sample_tokens(name: str, opts: Options) -> list[str]:
    """The sample tokens of scene ``name``'s keyframes, in order."""
    return [token(opts.seed, opts.version, name, "sample", k) for k in range(N_KEYFRAMES)]


def write_scene(scene: Scene, split: str, opts: Options, tables: TableWriter, stage: Path) -> dict:
    """Write one scene's records and files under ``stage``; returns its entry for the scripts file."""
    base = (opts.seed, opts.version, scene.name)
    t0_us = scene_start_us(scene.name, opts)
    rng = np.random.default_rng(np.random.SeedSequence([opts.seed, int(scene.name[-4:]), 77]))
    scene_tok, log_tok = token(*base, "scene"), token(*base, "log")
    log = log_record(scene.name, opts, t0_us, log_tok)
    tables.add("log", log)
    sensors = _write_calibration(tables, base, opts, rig.CAMERA_CHANNELS + (rig.LIDAR_CHANNEL,))

    kf_idx = [scene.ego.index(k * KEYFRAME_DT) for k in range(N_KEYFRAMES)]
    stamps = [t0_us + k * int(KEYFRAME_DT * 1e6) for k in range(N_KEYFRAMES)]
    sample_tok = sample_tokens(scene.name, opts)
    for k in range(N_KEYFRAMES):
        tables.add("sample", {"token": sample_tok[k], "timestamp": stamps[k],
                              "prev": sample_tok[k - 1] if k > 0 else "",
                              "next": sample_tok[k + 1] if k + 1 < N_KEYFRAMES else "",
                              "scene_token": scene_tok})
    agent_state = _agent_states(scene, kf_idx)
    ann_by_k, instance_of_agent, n_ann = _write_annotations(tables, scene, base, sample_tok, agent_state, rng)
    ctx = {"kf_idx": kf_idx, "stamps": stamps, "sample_tok": sample_tok, "logfile": log["logfile"]}
    _write_sensor_data(tables, scene, base, opts, stage, ctx, sensors, agent_state, ann_by_k, rng)

    description = f"llavida synthetic {scene.template}: " + ", ".join(
        f"{p.manoeuvre} {p.t_start:.1f}-{p.t_end:.1f}s" for p in scene.phases)
    tables.add("scene", {"token": scene_tok, "log_token": log_tok, "nbr_samples": N_KEYFRAMES,
                         "first_sample_token": sample_tok[0], "last_sample_token": sample_tok[-1],
                         "name": scene.name, "description": description})
    canbus.write(stage / "can_bus", scene.name, canbus.messages(scene, t0_us))
    return _scene_entry(scene, split, scene_tok, log, t0_us, stamps, ann_by_k, instance_of_agent, n_ann)
