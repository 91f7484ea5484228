"""Open-loop planning metrics, vectorised over samples (docs/metrics.md, both protocols).

Data in, numbers out: :func:`evaluate_arrays` takes stacked arrays and returns one block per protocol.
Occupancy stays bit-packed (``np.packbits(maps, axis=-1)``, (N, 6, 200, 25) uint8, the *stored* layouts):
only the cells a test touches are read, so 6019 samples never need the 1.4 GB of dense maps.
"""

from __future__ import annotations

import math

import numpy as np

from llavida_core.evaluation import protocols

PROTOCOLS = ("stp3", "uniad")
HORIZONS = ("1s", "2s", "3s")
HORIZON_STEPS = (1, 3, 5)  # step index of 1 s, 2 s, 3 s (steps are 0.5 s apart)
N_STEPS = 6

GRID = 200
RESOLUTION = 0.5
CELL0_CENTRE = -49.75  # centre of cell 0, metres
PACKED_WIDTH = GRID // 8

EGO_LENGTH = 4.084  # forward
EGO_WIDTH = 1.85
EGO_FORWARD_SHIFT = 0.5  # the box centre sits 0.5 m ahead of the sensor

# Coordinates are clipped to this before the integer cast: far beyond the grid, so every result is
# unchanged, and no cast can overflow.
_FAR = 1.0e6


def ego_box_cells() -> np.ndarray:
    """The ego box at zero displacement as (32, 2) integer (row = forward, column = lateral) cells.

    Corners in fractional cell units ((p + 49.75) / 0.5), filled with a pixel-centre-inside rule; for this
    axis-aligned box that is every integer strictly between the bounds (no bound is an integer).
    """
    fwd = (np.array([-EGO_LENGTH / 2, EGO_LENGTH / 2]) + EGO_FORWARD_SHIFT - CELL0_CENTRE) / RESOLUTION
    lat = (np.array([-EGO_WIDTH / 2, EGO_WIDTH / 2]) - CELL0_CENTRE) / RESOLUTION
    rows = np.arange(math.floor(fwd[0]) + 1, math.ceil(fwd[1]))
    cols = np.arange(math.floor(lat[0]) + 1, math.ceil(lat[1]))
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    return np.stack([rr.ravel(), cc.ravel()], axis=-1).astype(np.int64)


BOX_CELLS = ego_box_cells()


def protocol_x(traj_bev: np.ndarray, protocol: str) -> np.ndarray:
    """The trajectory as the protocol's collision tests see it: ST-P3 negates x once, UniAD not at all."""
    spec = protocols.get(protocol)
    out = np.array(traj_bev, dtype=np.float64)
    if spec.negate_x:
        out[..., 0] = -out[..., 0]
    return out


def _trunc_index(v: np.ndarray) -> np.ndarray:
    return np.trunc(np.clip(v, -_FAR, _FAR)).astype(np.int64)


def box_indices(traj_proto: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the 32 box cells per step, truncated toward zero and clipped to the grid.

    ``traj_proto`` is (..., 6, 2) after the protocol's x handling; the result is (..., 6, 32).
    """
    fwd = traj_proto[..., 1, None] / RESOLUTION
    lat = traj_proto[..., 0, None] / RESOLUTION
    rows = np.clip(_trunc_index(fwd + BOX_CELLS[:, 0]), 0, GRID - 1)
    cols = np.clip(_trunc_index(lat + BOX_CELLS[:, 1]), 0, GRID - 1)
    return rows, cols


def point_indices(traj_proto: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows, cols, inside) of the waypoint's own cell; a cell outside the grid is skipped, not clipped."""
    rows = _trunc_index((traj_proto[..., 1] - CELL0_CENTRE) / RESOLUTION)
    cols = _trunc_index((traj_proto[..., 0] - CELL0_CENTRE) / RESOLUTION)
    inside = (rows >= 0) & (rows < GRID) & (cols >= 0) & (cols < GRID)
    return np.clip(rows, 0, GRID - 1), np.clip(cols, 0, GRID - 1), inside


def lookup(packed: np.ndarray, rows: np.ndarray, cols: np.ndarray, protocol: str) -> np.ndarray:
    """Occupancy at metric-frame cells (rows forward, cols along the protocol's x) of packed stored maps.

    ``packed`` is (N, 6, 200, 25); ``rows``/``cols`` are (N, 6, ...). ST-P3 maps are stored image-like and
    the reference flips them on both axes before testing, so its cell (r, c) is stored cell (199-r, 199-c).
    """
    if protocols.get(protocol).flip_maps:
        rows, cols = GRID - 1 - rows, GRID - 1 - cols
    n = np.arange(rows.shape[0]).reshape((-1,) + (1,) * (rows.ndim - 1))
    t = np.arange(rows.shape[1]).reshape((1, -1) + (1,) * (rows.ndim - 2))
    byte = packed[n, t, rows, cols >> 3]
    return ((byte >> (7 - (cols & 7)).astype(np.uint8)) & 1).astype(bool)


def per_sample(pred_bev: np.ndarray, gt_bev: np.ndarray, gt_mask: np.ndarray, packed: np.ndarray,
               protocol: str) -> dict[str, np.ndarray]:
    """Per-sample, per-step values (N, 6): ``l2``, ``box`` and ``point`` collisions (GT-colliding steps
    already excluded), and ``gt_box`` (the GT box test)."""
    pred = np.asarray(pred_bev, dtype=np.float64)
    gt = np.asarray(gt_bev, dtype=np.float64)
    mask = np.asarray(gt_mask, dtype=np.float64)
    diff = pred - gt
    l2 = np.sqrt(mask[..., 0] * diff[..., 0] * diff[..., 0] + mask[..., 1] * diff[..., 1] * diff[..., 1])

    gt_p, pred_p = protocol_x(gt, protocol), protocol_x(pred, protocol)
    gt_box = lookup(packed, *box_indices(gt_p), protocol).any(axis=-1)
    box = lookup(packed, *box_indices(pred_p), protocol).any(axis=-1) & ~gt_box
    rows, cols, inside = point_indices(pred_p)
    point = lookup(packed, rows, cols, protocol) & inside & ~gt_box
    return {"l2": l2, "box": box, "point": point, "gt_box": gt_box}


def _column_means(values: np.ndarray) -> list[float]:
    # fsum: the correctly rounded sum, so the result does not depend on the order of the samples
    n = values.shape[0]
    return [math.fsum(values[:, t].tolist()) / n for t in range(values.shape[1])]


def horizon_values(per_step: list[float], protocol: str, scale: float = 1.0) -> dict[str, float]:
    """1 s / 2 s / 3 s and their mean: UniAD reads the step at the horizon, ST-P3 averages steps 0..horizon."""
    spec = protocols.get(protocol)
    out = {}
    for name, k in zip(HORIZONS, HORIZON_STEPS):
        out[name] = spec.horizon(per_step, k) * scale
    out["avg"] = (out["1s"] + out["2s"] + out["3s"]) / 3
    return out


def aggregate(values: dict[str, np.ndarray], protocol: str) -> dict:
    """A protocol block of OUT.json (without ``occupancy``) from :func:`per_sample` values."""
    n = int(values["l2"].shape[0])
    l2 = _column_means(values["l2"])
    box = _column_means(values["box"].astype(np.float64))
    point = _column_means(values["point"].astype(np.float64))
    return {
        "l2": horizon_values(l2, protocol),
        "collision": horizon_values(box, protocol, scale=100.0),
        "per_step": {"l2": l2, "box_collision": box, "point_collision": point},
        "num_samples": n,
        "gt_collision_samples": int(values["gt_box"].any(axis=1).sum()),
    }


def evaluate_arrays(pred_bev: np.ndarray, gt_traj_bev: np.ndarray, gt_mask: np.ndarray,
                    occ_stp3_packed: np.ndarray | None = None, occ_uniad_packed: np.ndarray | None = None,
                    protocols=PROTOCOLS) -> dict[str, dict]:
    """Score stacked arrays. pred / gt / mask: (N, 6, 2); occupancy: packed stored maps (N, 6, 200, 25).

    Returns ``{protocol: block}`` with the keys of OUT.json's protocol blocks except ``occupancy``.
    """
    occ = {"stp3": occ_stp3_packed, "uniad": occ_uniad_packed}
    n = len(pred_bev)
    if n == 0:
        raise ValueError("no samples to evaluate")
    for name, arr in (("predictions", pred_bev), ("gt_traj", gt_traj_bev), ("gt_traj_mask", gt_mask)):
        if np.shape(arr) != (n, N_STEPS, 2):
            raise ValueError(f"{name} has shape {np.shape(arr)}, expected ({n}, {N_STEPS}, 2)")
    out = {}
    for protocol in protocols:
        packed = occ.get(protocol)
        if packed is None:
            raise ValueError(f"no occupancy maps for protocol {protocol!r}")
        if packed.shape != (n, N_STEPS, GRID, PACKED_WIDTH) or packed.dtype != np.uint8:
            raise ValueError(f"{protocol} occupancy has shape {packed.shape} {packed.dtype}, expected packed "
                             f"({n}, {N_STEPS}, {GRID}, {PACKED_WIDTH}) uint8")
        out[protocol] = aggregate(per_sample(pred_bev, gt_traj_bev, gt_mask, packed, protocol), protocol)
    return out
