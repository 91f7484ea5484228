"""Drivable-area compliance (DAC) and PDMS-nuScenes, a named variant of NAVSIM v1's PDM score
(docs/metrics.md "Map metrics": every difference from NAVSIM is listed there; not comparable with NAVSIM
leaderboards).

Per sample: ``PDMS = NC * DAC * (5 * TTC + 5 * EP + 2 * C) / 12`` with
- NC: 0 if the plan's box meets an occupied cell of the UniAD occupancy GT at a step where it moves (a box
  that stands still is not at fault) and the GT box does not; else 1;
- DAC: 0 if a corner of the ego box at any planned step lies outside every drivable polygon; else 1;
- TTC: 0 if the box pushed ahead along its step by speed x 0.5 s or x 1.0 s meets the occupancy of that
  later step (where neither the plan nor the GT box already collides); else 1;
- EP: progress along the logged drive's path (the GT future from the origin), normalised by the logged
  drive's own, clipped to [0, 1]; 1 when the logged drive progresses under 5 m;
- C: the plan resampled to 10 Hz meets NAVSIM's six comfort bounds (pdm_comfort_metrics.py constants and
  Savitzky-Golay windows).
"""

from __future__ import annotations

import math

import numpy as np

from llavida_core.evaluation import metrics

STEP_S = 0.5
EGO_LENGTH, EGO_WIDTH, EGO_AHEAD = metrics.EGO_LENGTH, metrics.EGO_WIDTH, metrics.EGO_FORWARD_SHIFT
STOPPED_M = 0.05 * STEP_S  # NAVSIM's stopped speed (5e-2 m/s) over one step
HEADING_MIN_DELTA_M = 0.1  # shorter waypoint deltas keep the previous heading
TTC_LOOKAHEAD_STEPS = (1, 2)  # 0.5 s and 1.0 s ahead (NAVSIM: 0.3, 0.6, 0.9 s at 10 Hz)
EP_MIN_PROGRESS_M = 5.0
WEIGHTS = {"ttc": 5.0, "ep": 5.0, "c": 2.0}
COMFORT_HZ = 10
# navsim pdm_comfort_metrics.py
MAX_ABS_MAG_JERK, MAX_ABS_LAT_ACCEL = 8.37, 4.89
MAX_LON_ACCEL, MIN_LON_ACCEL = 2.40, -4.05
MAX_ABS_YAW_ACCEL, MAX_ABS_LON_JERK, MAX_ABS_YAW_RATE = 1.93, 4.13, 0.95


def headings(traj_bev: np.ndarray) -> np.ndarray:
    """(..., 6) BEV yaw (0 along +y, counter-clockwise) of each waypoint's delta; short deltas keep the last."""
    traj = np.asarray(traj_bev, dtype=np.float64)
    prev = np.concatenate([np.zeros_like(traj[..., :1, :]), traj[..., :-1, :]], axis=-2)
    delta = traj - prev
    yaw = np.arctan2(-delta[..., 0], delta[..., 1])
    moving = np.hypot(delta[..., 0], delta[..., 1]) >= HEADING_MIN_DELTA_M
    out = np.zeros(yaw.shape)
    last = np.zeros(yaw.shape[:-1])
    for t in range(yaw.shape[-1]):
        last = np.where(moving[..., t], yaw[..., t], last)
        out[..., t] = last
    return out


def box_corners(traj_bev: np.ndarray) -> np.ndarray:
    """(..., 6, 4, 2) corners of the ego box (centre 0.5 m ahead of the waypoint) turned by :func:`headings`."""
    traj = np.asarray(traj_bev, dtype=np.float64)
    yaw = headings(traj)[..., None]
    fwd = np.stack([-np.sin(yaw), np.cos(yaw)], axis=-1)  # unit forward in BEV
    right = np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)
    along = np.array([1, 1, -1, -1])[:, None] * EGO_LENGTH / 2 + EGO_AHEAD
    across = np.array([1, -1, -1, 1])[:, None] * EGO_WIDTH / 2
    return traj[..., None, :] + along * fwd + across * right


def drivable_geometry(polygons):
    """A prepared shapely geometry from ``[(exterior, [holes])]`` rings (see ``data/map_patch.py``)."""
    import shapely
    from shapely.geometry import MultiPolygon, Polygon

    geom = MultiPolygon([Polygon(ext, holes) for ext, holes in polygons]) if polygons else MultiPolygon()
    shapely.prepare(geom)
    return geom


def compliant(traj_bev: np.ndarray, drivable) -> bool:
    """DAC of one sample: every corner at every step on a drivable polygon (its boundary counts as on it)."""
    import shapely

    corners = box_corners(traj_bev).reshape(-1, 2)
    return bool(shapely.intersects_xy(drivable, corners[:, 0], corners[:, 1]).all())


def _occupied(traj_bev: np.ndarray, packed: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """(N, 6) UniAD box test of waypoints ``traj_bev`` (N, 6, 2) against the occupancy of ``steps`` (6,)."""
    rows, cols = metrics.box_indices(metrics.protocol_x(traj_bev, "uniad"))
    return metrics.lookup(packed[:, steps], rows, cols, "uniad").any(axis=-1)


def no_collision(pred, gt, packed) -> np.ndarray:
    steps = np.arange(metrics.N_STEPS)
    hit = _occupied(pred, packed, steps) & ~_occupied(gt, packed, steps)
    prev = np.concatenate([np.zeros_like(pred[:, :1]), pred[:, :-1]], axis=1)
    moving = np.hypot(*(pred - prev).transpose(2, 0, 1)) >= STOPPED_M
    return (~(hit & moving).any(axis=1)).astype(np.float64)


def time_to_collision(pred, gt, packed) -> np.ndarray:
    """1 where no step's box, pushed ahead by its speed for 0.5 s / 1.0 s, meets that later step's occupancy
    (a step where the plan itself or the GT box already collides is not counted, as NAVSIM skips objects
    already collided with)."""
    steps = np.arange(metrics.N_STEPS)
    prev = np.concatenate([np.zeros_like(pred[:, :1]), pred[:, :-1]], axis=1)
    velocity = (pred - prev) / STEP_S  # m/s along the step
    counted = ~_occupied(pred, packed, steps) & ~_occupied(gt, packed, steps)
    bad = np.zeros(len(pred), dtype=bool)
    for k in TTC_LOOKAHEAD_STEPS:
        later = np.minimum(steps + k, metrics.N_STEPS - 1)
        pushed = pred + velocity * (k * STEP_S)
        valid = (steps + k < metrics.N_STEPS) & counted[:, later]
        bad |= (_occupied(pushed, packed, later) & valid).any(axis=1)
    return (~bad).astype(np.float64)


def _arc_length(path: np.ndarray, valid: np.ndarray, point: np.ndarray) -> np.ndarray:
    """(N,) arc length along each polyline ``path`` (N, P, 2) (segments where ``valid`` (N, P-1)) of the
    point's nearest projection (shapely's ``project``)."""
    a, b = path[:, :-1], path[:, 1:]
    seg = b - a
    length = np.hypot(seg[..., 0], seg[..., 1])
    u = np.clip(((point[:, None] - a) * seg).sum(-1) / np.maximum(length * length, 1e-12), 0.0, 1.0)
    foot = a + u[..., None] * seg
    dist = np.hypot(*(point[:, None] - foot).transpose(2, 0, 1))
    dist = np.where(valid, dist, np.inf)
    best = dist.argmin(axis=1)
    before = np.concatenate([np.zeros((len(path), 1)), np.cumsum(np.where(valid, length, 0.0), axis=1)], axis=1)
    rows = np.arange(len(path))
    return before[rows, best] + u[rows, best] * length[rows, best]


def ego_progress(pred, gt, gt_mask) -> np.ndarray:
    """Progress along the logged path (origin, then the valid GT waypoints), over the logged drive's own."""
    valid = np.asarray(gt_mask).all(axis=-1).astype(bool)  # (N, 6)
    # a masked waypoint repeats the last valid one, so its segment has no length and no say
    path = np.concatenate([np.zeros_like(gt[:, :1]), gt], axis=1)
    for t in range(1, path.shape[1]):
        path[:, t] = np.where(valid[:, t - 1, None], path[:, t], path[:, t - 1])
    seg_valid = valid.copy()
    last = path[:, -1]
    logged = _arc_length(path, seg_valid, last)
    done = _arc_length(path, seg_valid, np.asarray(pred)[:, -1])
    ratio = np.clip(done / np.maximum(logged, 1e-12), 0.0, 1.0)
    return np.where(logged < EP_MIN_PROGRESS_M, 1.0, ratio)


def _savgol(values, window: int, poly: int, deriv: int = 0, dt: float = 1.0):
    from scipy.signal import savgol_filter

    window = min(window, values.shape[-1])
    return savgol_filter(values, window_length=window, polyorder=poly, deriv=deriv, delta=dt, axis=-1)


def comfortable(pred) -> np.ndarray:
    """1 where the plan at 10 Hz (linear between waypoints, from the origin) meets every comfort bound."""
    per_step = round(STEP_S * COMFORT_HZ)
    dt = 1.0 / COMFORT_HZ
    path = np.concatenate([np.zeros_like(pred[:, :1]), pred], axis=1)
    k = np.arange(metrics.N_STEPS * per_step + 1)
    lo = np.minimum(k // per_step, metrics.N_STEPS - 1)
    f = (k - lo * per_step)[:, None] / per_step
    xy = path[:, lo] * (1 - f) + path[:, lo + 1] * f  # linear between waypoints, (N, 31, 2)
    t = k * dt
    vel = np.gradient(xy, dt, axis=1)
    acc = np.gradient(vel, dt, axis=1)
    speed = np.hypot(vel[..., 0], vel[..., 1])
    yaw = np.unwrap(np.arctan2(-vel[..., 0], vel[..., 1]), axis=1)
    yaw = np.where(speed < 0.2, np.nan, yaw)  # heading of a standing car is undefined: hold the last
    yaw = _fill_forward(yaw)
    fwd = np.stack([-np.sin(yaw), np.cos(yaw)], -1)
    left = np.stack([-np.cos(yaw), -np.sin(yaw)], -1)
    n = len(t)
    lon = _savgol((acc * fwd).sum(-1), n, 2)
    lat = _savgol((acc * left).sum(-1), n, 2)
    mag = _savgol(np.hypot(acc[..., 0], acc[..., 1]), 8, 2)
    jerk = _savgol(mag, n, 2, 1, dt)
    lon_jerk = _savgol(_savgol((acc * fwd).sum(-1), 8, 2), n, 2, 1, dt)
    yaw_rate = _savgol(yaw, 5, 2, 1, dt)
    yaw_acc = _savgol(yaw, 5, 3, 2, dt)
    ok = ((lon > MIN_LON_ACCEL) & (lon < MAX_LON_ACCEL)).all(1) & (np.abs(lat) < MAX_ABS_LAT_ACCEL).all(1)
    ok &= (np.abs(jerk) < MAX_ABS_MAG_JERK).all(1) & (np.abs(lon_jerk) < MAX_ABS_LON_JERK).all(1)
    ok &= (np.abs(yaw_rate) < MAX_ABS_YAW_RATE).all(1) & (np.abs(yaw_acc) < MAX_ABS_YAW_ACCEL).all(1)
    return ok.astype(np.float64)


def _fill_forward(yaw: np.ndarray) -> np.ndarray:
    out = yaw.copy()
    for j in range(out.shape[1]):
        col = out[:, j]
        fill = out[:, j - 1] if j else np.zeros(len(out))
        out[:, j] = np.where(np.isnan(col), fill, col)
    return out


def pdms_parts(pred, gt, gt_mask, packed_uniad, dac) -> dict[str, np.ndarray]:
    """Per-sample parts (N,) in [0, 1] and the score; ``dac`` is the (N,) compliance from :func:`compliant`."""
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    parts = {"nc": no_collision(pred, gt, packed_uniad), "dac": np.asarray(dac, dtype=np.float64),
             "ttc": time_to_collision(pred, gt, packed_uniad), "ep": ego_progress(pred, gt, np.asarray(gt_mask)),
             "c": comfortable(pred)}
    weighted = sum(WEIGHTS[k] * parts[k] for k in WEIGHTS) / sum(WEIGHTS.values())
    parts["pdms"] = parts["nc"] * parts["dac"] * weighted
    return parts


def mean_percent(values: np.ndarray) -> float:
    return 100.0 * math.fsum(np.asarray(values, dtype=np.float64).tolist()) / len(values) if len(values) else math.nan
