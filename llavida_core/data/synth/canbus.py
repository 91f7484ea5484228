"""CAN-bus files of the nuScenes CAN bus expansion, as `NuScenesCanBus.get_messages` reads them.

`can_bus/<scene>_<message>.json`: `pose` (50 Hz), `vehicle_monitor` (2 Hz), `steeranglefeedback` (100 Hz),
`route` (baseline route points) and `meta` (per-message key statistics). `ms_imu`, `zoesensors` and
`zoe_veh_info` are not written (nothing in llavida reads them; they would double the size).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from llavida_core.data.synth.rig import STEERING_RATIO, yaw_quaternion
from llavida_core.data.synth.scenario import SIM_DT, Scene
from llavida_core.data.synth.tables import dumps

WHEEL_RADIUS_M = 0.31


def _r(v, nd=4):
    return round(float(v), nd)


def messages(scene: Scene, t0_us: int) -> dict[str, object]:
    """All CAN messages of a scene; ``t0_us`` is the first keyframe's timestamp."""
    ego = scene.ego
    utime = (t0_us + np.round(ego.t * 1e6)).astype(np.int64)
    lat_acc = ego.speed * ego.yaw_rate
    signal_left = np.zeros(len(ego.t), dtype=bool)
    signal_right = np.zeros(len(ego.t), dtype=bool)
    for p in scene.phases:
        if p.axis != "lateral":
            continue
        inside = (ego.t >= p.t_start - 1.5) & (ego.t <= p.t_end)
        if p.manoeuvre.endswith("left"):
            signal_left |= inside
        else:
            signal_right |= inside

    pose = []
    for k in range(0, len(ego.t), round(0.02 / SIM_DT)):
        pose.append({
            "accel": [_r(ego.accel[k]), _r(lat_acc[k]), 0.0],
            "orientation": [_r(q, 8) for q in yaw_quaternion(float(ego.yaw[k]))],
            "pos": [_r(ego.x[k]), _r(ego.y[k]), 0.0],
            "rotation_rate": [0.0, 0.0, _r(ego.yaw_rate[k], 5)],
            "utime": int(utime[k]),
            "vel": [_r(ego.speed[k]), 0.0, 0.0],
        })
    steer = [{"utime": int(utime[k]), "value": _r(ego.steer[k] * STEERING_RATIO, 5)} for k in range(len(ego.t))]
    monitor = []
    step = round(0.5 / SIM_DT)
    for k in range(3, len(ego.t), step):
        a, v = float(ego.accel[k]), float(ego.speed[k])
        braking = a < -0.1 or v < 0.05
        rpm = v / (2 * math.pi * WHEEL_RADIUS_M) * 60
        monitor.append({
            "available_distance": 150, "battery_level": 80,
            "brake": int(min(126, max(0.0, -a) * 30)) if braking else 0,
            "brake_light": int(braking), "brake_switch": 3 if braking else 1,
            "gear_position": 7,
            "left_signal": int(signal_left[k]), "right_signal": int(signal_right[k]),
            "rear_left_rpm": _r(rpm, 2), "rear_right_rpm": _r(rpm, 2),
            "steering": _r(math.degrees(ego.steer[k] * STEERING_RATIO), 2),
            "steering_speed": 0,
            "throttle": int(min(1000, max(0.0, a) * 150)) if not braking else 0,
            "utime": int(utime[k]),
            "vehicle_speed": _r(v * 3.6, 3),
            "yaw_rate": _r(math.degrees(ego.yaw_rate[k]), 3),
        })
    s_lo, s_hi = float(ego.s.min()) - 20.0, float(ego.s.max()) + 40.0
    s = np.arange(s_lo, s_hi, 2.0)
    # The baseline route: the centre of the lane the ego drives in (lane changes included).
    x, y, _ = scene.road.pose(s, np.array([scene.offsets(float(v)) for v in s]))
    route = [[_r(a, 3), _r(b, 3)] for a, b in zip(x, y)]
    out = {"pose": pose, "steeranglefeedback": steer, "vehicle_monitor": monitor, "route": route}
    out["meta"] = _meta(out)
    return out


def _meta(msgs: dict) -> dict:
    meta = {}
    for name in ("pose", "steeranglefeedback", "vehicle_monitor"):
        rows = msgs[name]
        utimes = [r["utime"] for r in rows]
        entry = {"message_count": len(rows),
                 "message_freq": round((len(rows) - 1) / ((utimes[-1] - utimes[0]) * 1e-6), 3) if len(rows) > 1
                 else 0.0}
        for key in rows[0]:
            if key == "utime":
                continue
            vals = np.array([r[key] for r in rows], dtype=float)
            entry[key] = {"min": np.round(vals.min(axis=0), 4).tolist(), "max": np.round(vals.max(axis=0), 4).tolist(),
                          "mean": np.round(vals.mean(axis=0), 4).tolist()}
        meta[name] = entry
    return meta


def write(folder: Path, scene_name: str, msgs: dict) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, content in msgs.items():
        path = folder / f"{scene_name}_{name}.json"
        if isinstance(content, list):
            text = "[\n" + ",\n".join(dumps(r) for r in content) + "\n]\n"
        else:
            text = dumps(content) + "\n"
        path.write_text(text, encoding="utf-8")
        paths.append(path)
    return paths
