"""Curb-collision rate (CCR) exactly as BEV-Planner computes it (docs/metrics.md "Curb collisions").

Two parts, each a transcription of the reference (NVlabs/BEV-Planner, see docs/metrics.md for files and lines):

- :func:`boundary_raster`: the road boundary lines (rings of the union of ``road_segment`` and ``lane``
  polygons in the BEV patch) resampled to 20 points each and drawn as 1-px lines (``cv2.line``) on a
  1000 x 1000, 0.1 m grid; one static raster serves every future step.
- :func:`box_hits`: the yawed ego-box raster test of its ``evaluate_single_coll``: the 4.084 x 1.85 m box, its
  cells rotated by the heading of each waypoint delta (0 when the delta is under 1 m), rounded, added to the
  waypoint in cells, truncated and clipped to the grid.

The reference works in its ego frame (x forward, y left) in float32; our BEV frame is LIDAR_TOP (x right, y
forward), a rotation by -90 degrees away (:func:`to_reference_frame`, orientation kept). Its waypoints are
IMU positions and its box sits ``0.5 + 0.985793`` m ahead of them (0.985793 m: LiDAR ahead of the IMU); ours
are LiDAR positions, so the same place in the world is 0.5 m ahead (:data:`BOX_AHEAD_LIDAR_M`).
"""

from __future__ import annotations

import numpy as np

GRID = 1000
DX = np.float32(0.1)  # metres per cell (X_BOUND / Y_BOUND = [-50, 50, 0.1])
BX = np.float32(-50.0 + 0.1 / 2.0)  # centre of cell 0
EGO_LENGTH, EGO_WIDTH = 4.084, 1.85
BOX_AHEAD_REFERENCE_M = 0.5 + 0.985793  # ahead of the reference's IMU waypoints
BOX_AHEAD_LIDAR_M = 0.5  # the same box place ahead of our LiDAR waypoints
POINTS_PER_LINE = 20  # map_fixed_ptsnum_per_line
PATCH_X_M, PATCH_Y_M = 51.2, 25.0  # half-sizes of the (50, 102.4) patch, reference frame: clamp bounds
HEADING_MIN_DELTA_M = 1.0  # a shorter waypoint delta keeps heading 0
HORIZON_STEPS = (2, 4, 6)  # 1 s, 2 s, 3 s: steps up to the horizon


def to_reference_frame(points_bev) -> np.ndarray:
    """BEV (x right, y forward) -> the reference's ego frame (x forward, y left): (x, y) -> (y, -x)."""
    p = np.asarray(points_bev, dtype=np.float64)
    return np.stack([p[..., 1], -p[..., 0]], axis=-1)


def resample(line_ref: np.ndarray, n: int = POINTS_PER_LINE) -> np.ndarray:
    """``LiDARInstanceLines.fixed_num_sampled_points``: ``n`` points evenly spaced by length along the line
    (shapely's ``interpolate``, here as a vectorised linear interpolation), float32, clamped to the patch."""
    line = np.asarray(line_ref, dtype=np.float64)
    along = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(line, axis=0).T))])
    at = np.linspace(0.0, along[-1], n)
    xy = np.stack([np.interp(at, along, line[:, 0]), np.interp(at, along, line[:, 1])], -1).astype(np.float32)
    xy[:, 0] = np.clip(xy[:, 0], -PATCH_X_M, PATCH_X_M)
    xy[:, 1] = np.clip(xy[:, 1], -PATCH_Y_M, PATCH_Y_M)
    return xy


def _pixels(line_bev, resampled: bool) -> np.ndarray:
    ref = to_reference_frame(line_bev).astype(np.float32) if resampled else resample(to_reference_frame(line_bev))
    return ((ref - BX) / DX).clip(0, GRID - 1).astype(np.int32)


def draw_boundary(image: np.ndarray, lines_bev, resampled: bool = False, value: int = 1) -> np.ndarray:
    """Draw the lines into ``image`` (1000, 1000) uint8: row = reference y, column = reference x
    (``LoadFutBoxInfo``: ``cv2.line`` of thickness 1 between consecutive resampled points; ``cv2.polylines``
    draws the same pixels). ``resampled``: ``lines_bev`` is an (L, 20, 2) array of :func:`resample`'s
    points (as the map GT stores them). ``value`` 0 erases what the same call with 1 drew."""
    import cv2

    if resampled:
        polylines = list(_pixels(lines_bev, True)) if len(lines_bev) else []
    else:
        polylines = [_pixels(line, False) for line in lines_bev if len(line) >= 2]
    if polylines:
        cv2.polylines(image, polylines, isClosed=False, color=value, thickness=1)
    return image


def boundary_raster(lines_bev, resampled: bool = False) -> np.ndarray:
    """A new (1000, 1000) raster of the lines (:func:`draw_boundary`)."""
    return draw_boundary(np.zeros((GRID, GRID), dtype=np.uint8), lines_bev, resampled)


def _box_cells(ahead_m: float) -> np.ndarray:
    """skimage ``polygon`` of the axis-aligned box: (K, 2) float (forward, lateral) cell indices, as ``rc``."""
    fwd = (np.array([-EGO_LENGTH / 2 + ahead_m, EGO_LENGTH / 2 + ahead_m]) - float(BX)) / float(DX)
    lat = (np.array([-EGO_WIDTH / 2, EGO_WIDTH / 2]) - float(BX)) / float(DX)
    # pixel centres strictly inside (no bound falls on an integer for these constants)
    rows = np.arange(int(np.floor(fwd[0])) + 1, int(np.ceil(fwd[1])))
    cols = np.arange(int(np.floor(lat[0])) + 1, int(np.ceil(lat[1])))
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    return np.stack([rr.ravel(), cc.ravel()], axis=-1).astype(np.int64)


def _headings(traj_ref: np.ndarray) -> np.ndarray:
    """(..., 6) float32: atan2 of each waypoint delta (from the origin for the first), 0 under 1 m."""
    traj = np.asarray(traj_ref, dtype=np.float32)
    with_ego = np.concatenate([np.zeros_like(traj[..., :1, :]), traj], axis=-2)
    delta = with_ego[..., 1:, :] - with_ego[..., :-1, :]
    angle = np.arctan2(delta[..., 1], delta[..., 0]).astype(np.float32)
    norm = np.sqrt((delta * delta).sum(axis=-1))
    return np.where(norm < HEADING_MIN_DELTA_M, np.float32(0.0), angle).astype(np.float32)


def box_hits(traj_ref, raster: np.ndarray, ahead_m: float = BOX_AHEAD_REFERENCE_M) -> np.ndarray:
    """(..., 6) bool: does the yawed box at each waypoint touch a raster cell (``evaluate_single_coll``)?

    ``traj_ref`` is (..., 6, 2) in the reference frame; ``ahead_m`` the box centre ahead of the waypoint;
    ``raster`` (1000, 1000), or (B, 1000, 1000) with ``traj_ref`` (B, ..., 6, 2): one raster per row.
    """
    traj = np.asarray(traj_ref, dtype=np.float32)
    offset = np.float32(BX) / np.float32(DX)  # float32, as bx / dx in the reference
    rc_ori = _box_cells(ahead_m) + offset  # float64, (K, 2)
    a = -_headings(traj)
    cos, sin = np.cos(a), np.sin(a)
    rot = np.stack([np.stack([cos, -sin], -1), np.stack([sin, cos], -1)], -2)  # (..., 6, 2, 2) float32
    rc_yaw = np.round(np.matmul(rc_ori, rot) - offset).astype(np.int64)  # (..., 6, K, 2)
    cells = (traj / DX).astype(np.float32)[..., None, :] + rc_yaw
    r = np.clip(cells[..., 0].astype(np.int32), 0, GRID - 1)
    c = np.clip(cells[..., 1].astype(np.int32), 0, GRID - 1)
    if raster.ndim == 2:
        return raster[c, r].any(axis=-1)
    b = np.arange(len(raster), dtype=np.int64).reshape((-1,) + (1,) * (r.ndim - 1))
    flat = (b * GRID + c) * GRID + r
    return np.take(raster.reshape(-1), flat).any(axis=-1)


def curb_steps(pred_bev, gt_bev, raster: np.ndarray, ahead_m: float = BOX_AHEAD_LIDAR_M) -> np.ndarray:
    """(6,) bool per step: the plan's box touches the boundary where the GT's box does not (``ignore_gt=False``)."""
    hits = box_hits(to_reference_frame(np.stack([pred_bev, gt_bev])), raster, ahead_m)
    return hits[0] & ~hits[1]


def curb_steps_many(pred_bev, gt_bev, lines: list, resampled: bool = True, chunk: int = 64,
                    ahead_m: float = BOX_AHEAD_LIDAR_M) -> np.ndarray:
    """(N, 6) :func:`curb_steps` of N samples, ``lines[i]`` the boundary lines of sample i (with
    ``resampled``: an (L, 20, 2) array); rasters are made ``chunk`` at a time (64 MB each)."""
    pred = np.asarray(pred_bev, dtype=np.float64)
    gt = np.asarray(gt_bev, dtype=np.float64)
    out = np.zeros(pred.shape[:2], dtype=bool)
    image = np.zeros((min(chunk, len(pred)), GRID, GRID), dtype=np.uint8)
    for start in range(0, len(pred), chunk):
        stop = min(start + chunk, len(pred))
        for b in range(stop - start):
            draw_boundary(image[b], lines[start + b], resampled)
        both = to_reference_frame(np.stack([pred[start:stop], gt[start:stop]], axis=1))  # (B, 2, 6, 2)
        hits = box_hits(both, image[: stop - start], ahead_m)
        out[start:stop] = hits[:, 0] & ~hits[:, 1]
        for b in range(stop - start):  # erase exactly what was drawn: cheaper than clearing 64 MB
            draw_boundary(image[b], lines[start + b], resampled, value=0)
    return out


def ccr(per_step: np.ndarray) -> dict[str, float]:
    """CCR in % from (N, 6) per-step flags of samples with a complete future: a sample counts at a horizon
    if it hits at any step up to it (``naive_planner.get_bboxes``); avg = mean of 1/2/3 s."""
    flags = np.asarray(per_step, dtype=bool)
    out = {}
    for name, k in zip(("1s", "2s", "3s"), HORIZON_STEPS):
        out[name] = 100.0 * float(flags[:, :k].any(axis=1).mean()) if len(flags) else float("nan")
    out["avg"] = (out["1s"] + out["2s"] + out["3s"]) / 3
    return out
