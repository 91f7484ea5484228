"""A straightforward per-sample implementation of docs/metrics.md, written apart from :mod:`.metrics`.

It mirrors the reference evaluator's shape (one sample at a time, dense maps, the ST-P3 map flipped
before the test, Python integer truncation) and exists only to cross-check the vectorised code: the
tests and ``llavida bench evaluator`` require both to give identical numbers.
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np

from llavida_core.evaluation import protocols

_GRID, _RES, _START = 200, 0.5, -50.0
_BX = _START + _RES / 2  # centre of cell 0
_LENGTH, _WIDTH = 4.084, 1.85


def _inside_polygon(px: float, py: float, poly: list[tuple[float, float]]) -> bool:
    """Even-odd ray casting: is the point strictly inside the polygon?"""
    inside = False
    j = len(poly) - 1
    for i in range(len(poly)):
        (xi, yi), (xj, yj) = poly[i], poly[j]
        if (yi > py) != (yj > py) and px < (xj - xi) * (py - yi) / (yj - yi) + xi:
            inside = not inside
        j = i
    return inside


@cache
def box_cells() -> tuple[tuple[int, int], ...]:
    """Cells (row = forward, col = lateral) whose centre lies inside the ego box at the origin."""
    corners = [(-_LENGTH / 2 + 0.5, _WIDTH / 2), (_LENGTH / 2 + 0.5, _WIDTH / 2),
               (_LENGTH / 2 + 0.5, -_WIDTH / 2), (-_LENGTH / 2 + 0.5, -_WIDTH / 2)]  # (forward, lateral) m
    poly = [((f - _BX) / _RES, (s - _BX) / _RES) for f, s in corners]  # (row, col) in cell units
    return tuple((r, c) for r in range(_GRID) for c in range(_GRID) if _inside_polygon(r, c, poly))


def _box_collides(x: float, y: float, occ_t: np.ndarray, cells) -> bool:
    for r0, c0 in cells:
        r = min(max(int(r0 + y / _RES), 0), _GRID - 1)
        c = min(max(int(c0 + x / _RES), 0), _GRID - 1)
        if occ_t[r, c]:
            return True
    return False


def evaluate_sample(pred, gt, mask, occ_stored: np.ndarray, protocol: str, cells) -> dict:
    """One sample: per-step L2, box and point collisions (GT-box steps excluded), GT box collisions."""
    spec = protocols.get(protocol)
    occ = np.flip(occ_stored, axis=(1, 2)) if spec.flip_maps else occ_stored
    sign = -1.0 if spec.negate_x else 1.0
    l2, box, point, gt_box = [], [], [], []
    for t in range(6):
        px, py = float(pred[t][0]), float(pred[t][1])
        gx, gy = float(gt[t][0]), float(gt[t][1])
        dx, dy = px - gx, py - gy
        l2.append(math.sqrt(float(mask[t][0]) * dx * dx + float(mask[t][1]) * dy * dy))
        g = _box_collides(sign * gx, gy, occ[t], cells)
        gt_box.append(g)
        box.append(False if g else _box_collides(sign * px, py, occ[t], cells))
        r, c = int((py - _BX) / _RES), int((sign * px - _BX) / _RES)
        point.append(not g and 0 <= r < _GRID and 0 <= c < _GRID and bool(occ[t][r, c]))
    return {"l2": l2, "box": box, "point": point, "gt_box": gt_box}


def _horizons(per_step: list[float], protocol: str, scale: float = 1.0) -> dict[str, float]:
    spec = protocols.get(protocol)
    out = {}
    for name, k in (("1s", 1), ("2s", 3), ("3s", 5)):
        out[name] = spec.horizon(per_step, k) * scale
    out["avg"] = (out["1s"] + out["2s"] + out["3s"]) / 3
    return out


def evaluate_reference(pred, gt_traj, gt_mask, occ_packed: dict[str, np.ndarray], protocols) -> dict:
    """Same contract as :func:`llavida_core.evaluation.metrics.evaluate_arrays` (dict of packed maps)."""
    cells = box_cells()
    out = {}
    for protocol in protocols:
        rows = {"l2": [], "box": [], "point": []}
        gt_collision_samples = 0
        for i in range(len(pred)):
            dense = np.unpackbits(occ_packed[protocol][i], axis=-1, count=_GRID).astype(bool)
            s = evaluate_sample(pred[i], gt_traj[i], gt_mask[i], dense, protocol, cells)
            for key, values in rows.items():
                values.append(s[key])
            gt_collision_samples += any(s["gt_box"])
        n = len(pred)
        per_step = {key: [math.fsum(float(r[t]) for r in rows[key]) / n for t in range(6)] for key in rows}
        out[protocol] = {
            "l2": _horizons(per_step["l2"], protocol),
            "collision": _horizons(per_step["box"], protocol, 100.0),
            "per_step": {"l2": per_step["l2"], "box_collision": per_step["box"],
                         "point_collision": per_step["point"]},
            "num_samples": n,
            "gt_collision_samples": gt_collision_samples,
        }
    return out
