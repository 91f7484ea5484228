"""A stand-in detector for tests and demos: a detection-submission file made from GT annotations with noise.

From the annotations of each keyframe (global frame, the ten detection classes) it draws Gaussian noise on
position, yaw and velocity, drops objects (misses), swaps classes with a similar one (confusions), adds false
positives around the ego, and leaves a few samples out of the file entirely. Deterministic for a seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from llavida_core.detections import (
    DETECTION_NAMES,
    Detection,
    category_to_detection_name,
    submission_to_json,
)
from llavida_core.geometry import quat_to_rotmat, rotation_to_quat

# The class a detector most plausibly confuses each class with.
CONFUSIONS = {
    "car": "truck", "truck": "car", "bus": "truck", "trailer": "truck", "construction_vehicle": "truck",
    "pedestrian": "bicycle", "bicycle": "motorcycle", "motorcycle": "bicycle", "traffic_cone": "barrier",
    "barrier": "traffic_cone",
}
# Typical sizes (w, l, h) for false positives.
TYPICAL_SIZE_WLH = {
    "car": (1.9, 4.6, 1.7), "truck": (2.5, 7.0, 3.0), "bus": (2.9, 11.0, 3.5), "trailer": (2.9, 12.0, 3.9),
    "construction_vehicle": (2.8, 6.5, 3.2), "pedestrian": (0.7, 0.7, 1.8), "motorcycle": (0.8, 2.1, 1.5),
    "bicycle": (0.6, 1.7, 1.3), "traffic_cone": (0.4, 0.4, 1.0), "barrier": (2.5, 0.5, 1.0),
}


@dataclass(frozen=True)
class NoiseConfig:
    position_sigma_m: float = 0.25
    yaw_sigma_rad: float = 0.05
    velocity_sigma_mps: float = 0.2
    miss_rate: float = 0.1
    confusion_rate: float = 0.05
    false_positives_per_sample: float = 1.0  # Poisson mean
    false_positive_radius_m: float = 40.0
    missing_samples: int = 2  # samples left out of the file


def annotation_velocity_global(nusc, ann: dict) -> np.ndarray:
    """(vx, vy) from the neighbouring annotations of the same instance (central difference; zeros when alone)."""
    prev_tok, next_tok = ann["prev"], ann["next"]
    first = nusc.get("sample_annotation", prev_tok) if prev_tok else ann
    last = nusc.get("sample_annotation", next_tok) if next_tok else ann
    if first is last:
        return np.zeros(2)
    t0 = nusc.get("sample", first["sample_token"])["timestamp"] / 1e6
    t1 = nusc.get("sample", last["sample_token"])["timestamp"] / 1e6
    if t1 <= t0:
        return np.zeros(2)
    return (np.asarray(last["translation"][:2]) - np.asarray(first["translation"][:2])) / (t1 - t0)


def _rotate_yaw(q_wxyz, dyaw: float) -> tuple[float, ...]:
    c, s = np.cos(dyaw), np.sin(dyaw)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return tuple(float(v) for v in rotation_to_quat(rz @ quat_to_rotmat(q_wxyz)))


def _yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return (float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2)))


def make_noisy_detections(nusc, sample_tokens: list[str] | None = None, *, config: NoiseConfig | None = None,
                          seed: int = 0) -> dict:
    """A detection-submission object (``{"meta", "results"}``) for ``sample_tokens`` (default: every sample
    of ``nusc.sample``). The left-out samples are listed in ``meta["left_out_samples"]`` for tests."""
    cfg = config or NoiseConfig()
    rng = np.random.default_rng(seed)
    tokens = list(sample_tokens) if sample_tokens is not None else [s["token"] for s in nusc.sample]
    n_out = min(cfg.missing_samples, len(tokens))
    left_out = {tokens[i] for i in rng.choice(len(tokens), size=n_out, replace=False)} if n_out else set()
    results: dict[str, list[Detection]] = {}
    for token in tokens:
        sample = nusc.get("sample", token)
        dets: list[Detection] = []
        for ann_token in sample["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            cls = category_to_detection_name(ann["category_name"])
            # Draw every number for every annotation so the stream (and the file) does not depend on
            # which branches were taken before.
            u_miss, u_conf, score = rng.random(), rng.random(), rng.uniform(0.35, 0.95)
            dpos = rng.normal(0.0, cfg.position_sigma_m, 2)
            dyaw = rng.normal(0.0, cfg.yaw_sigma_rad)
            dvel = rng.normal(0.0, cfg.velocity_sigma_mps, 2)
            if cls is None or u_miss < cfg.miss_rate:
                continue
            if u_conf < cfg.confusion_rate:
                cls = CONFUSIONS[cls]
            x, y, z = ann["translation"]
            vel = annotation_velocity_global(nusc, ann) + dvel
            dets.append(Detection(token, (float(x + dpos[0]), float(y + dpos[1]), float(z)),
                                  tuple(float(v) for v in ann["size"]), _rotate_yaw(ann["rotation"], dyaw),
                                  (float(vel[0]), float(vel[1])), cls, float(score), ""))
        n_fp = int(rng.poisson(cfg.false_positives_per_sample))
        ego = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
        for _ in range(n_fp):
            cls = str(DETECTION_NAMES[int(rng.integers(len(DETECTION_NAMES)))])
            r = cfg.false_positive_radius_m * np.sqrt(rng.random())
            a, yaw, score = rng.uniform(-np.pi, np.pi), rng.uniform(-np.pi, np.pi), rng.uniform(0.05, 0.5)
            x, y = ego["translation"][0] + r * np.cos(a), ego["translation"][1] + r * np.sin(a)
            dets.append(Detection(token, (float(x), float(y), float(ego["translation"][2])),
                                  TYPICAL_SIZE_WLH[cls], _yaw_quat(yaw), (0.0, 0.0), cls, float(score), ""))
        if token not in left_out:
            results[token] = dets
    sub = submission_to_json(results)
    sub["meta"]["left_out_samples"] = sorted(left_out)
    return sub
