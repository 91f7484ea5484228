"""Map GT in a dataset: ``DS/gt/map_<split>.npz`` (docs/data-format.md "Map GT"), packed and read.

Per sample, in GT order: the boundary lines already resampled as the reference does (20 points each,
float32 BEV, :func:`llavida_core.evaluation.curb.resample`) and the drivable polygons (float64 BEV rings,
each polygon an exterior and its holes). Flat arrays with offsets, no pickles:

- ``tokens`` (N,) unicode, ``has_map`` (N,) bool;
- ``boundary`` (L, 20, 2) float32, ``boundary_offsets`` (N + 1,) int64: sample i owns lines [o_i, o_i+1);
- ``ring_points`` (P, 2) float64, ``ring_offsets`` (R + 1,) int64, ``ring_is_hole`` (R,) bool,
  ``sample_rings`` (N + 1,) int64: sample i owns rings [s_i, s_i+1); a hole belongs to the exterior before it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from llavida_core.errors import UserError
from llavida_core.evaluation.curb import POINTS_PER_LINE, resample, to_reference_frame
from llavida_core.evaluation.map_metrics import MapGT

COORD_LIMIT_M = 1.0e4  # a BEV coordinate beyond this is not a map patch


def map_path(root, split: str) -> Path:
    return Path(root) / "gt" / f"map_{split}.npz"


def resampled_boundary(lines_bev: list) -> np.ndarray:
    """(L, 20, 2) float32 BEV of each line resampled in the reference frame (exact 90-degree turns)."""
    out = [resample(to_reference_frame(line)) for line in lines_bev if len(line) >= 2]
    if not out:
        return np.zeros((0, POINTS_PER_LINE, 2), dtype=np.float32)
    ref = np.stack(out)
    return np.stack([-ref[..., 1], ref[..., 0]], axis=-1).astype(np.float32)  # reference -> BEV


def pack(tokens: list[str], patches: list) -> dict[str, np.ndarray]:
    """Arrays of the file from per-sample ``(boundary lines, drivable polygons)`` or None (no map)."""
    lines, line_off, points, ring_off, holes, sample_rings = [], [0], [], [0], [], [0]
    for patch in patches:
        if patch is not None:
            boundary, drivable = patch
            lines.append(resampled_boundary(boundary))
            for exterior, interiors in drivable:
                for k, ring in enumerate([exterior, *interiors]):
                    points.append(np.asarray(ring, dtype=np.float64))
                    ring_off.append(ring_off[-1] + len(ring))
                    holes.append(k > 0)
        line_off.append(line_off[-1] + (len(lines[-1]) if patch is not None else 0))
        sample_rings.append(len(holes))
    return {
        "tokens": np.array(tokens, dtype=np.str_),
        "has_map": np.array([p is not None for p in patches], dtype=bool),
        "boundary": np.concatenate(lines) if lines else np.zeros((0, POINTS_PER_LINE, 2), np.float32),
        "boundary_offsets": np.array(line_off, dtype=np.int64),
        "ring_points": np.concatenate(points) if points else np.zeros((0, 2)),
        "ring_offsets": np.array(ring_off, dtype=np.int64),
        "ring_is_hole": np.array(holes, dtype=bool),
        "sample_rings": np.array(sample_rings, dtype=np.int64),
    }


def _offsets_ok(off: np.ndarray, total: int, count: int) -> bool:
    return off.ndim == 1 and len(off) == count + 1 and off[0] == 0 and off[-1] == total and (np.diff(off) >= 0).all()


def _check(path: Path, z: dict) -> None:
    n = len(z["tokens"])
    checks = [
        ("has_map", z["has_map"].shape == (n,) and z["has_map"].dtype == bool),
        ("boundary", z["boundary"].ndim == 3 and z["boundary"].shape[1:] == (POINTS_PER_LINE, 2)),
        ("boundary_offsets", _offsets_ok(z["boundary_offsets"], len(z["boundary"]), n)),
        ("ring_offsets", _offsets_ok(z["ring_offsets"], len(z["ring_points"]), len(z["ring_is_hole"]))),
        ("sample_rings", _offsets_ok(z["sample_rings"], len(z["ring_is_hole"]), n)),
        ("boundary", bool(np.isfinite(z["boundary"]).all() and (np.abs(z["boundary"]) < COORD_LIMIT_M).all())),
        ("ring_points", bool(np.isfinite(z["ring_points"]).all() and (np.abs(z["ring_points"]) < COORD_LIMIT_M).all())),
    ]
    for name, ok in checks:
        if not ok:
            raise UserError(f"{path}: field {name!r} is not a map GT array (rebuild the dataset)")


def _polygons(z: dict, i: int) -> list:
    rings = range(int(z["sample_rings"][i]), int(z["sample_rings"][i + 1]))
    out: list = []
    for r in rings:
        ring = z["ring_points"][z["ring_offsets"][r]:z["ring_offsets"][r + 1]]
        if z["ring_is_hole"][r] and out:
            out[-1][1].append(ring)
        else:
            out.append((ring, []))
    return out


def load_map_gt(root, split: str, tokens: list[str]) -> MapGT | None:
    """The map GT of ``tokens`` (in that order); None when the dataset has no map file (built without maps)."""
    import zipfile

    path = map_path(root, split)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as f:
            z = {k: f[k] for k in ("tokens", "has_map", "boundary", "boundary_offsets", "ring_points",
                                   "ring_offsets", "ring_is_hole", "sample_rings")}
    except (KeyError, OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise UserError(f"{path}: not a map GT file ({str(e).splitlines()[0] if str(e) else type(e).__name__})")
    _check(path, z)
    index = {t: i for i, t in enumerate(z["tokens"].tolist())}
    missing = [t for t in tokens if t not in index]
    if missing:
        raise UserError(f"{path}: no map GT for sample {missing[0]} ({len(missing)} missing; rebuild the dataset)")
    rows = [index[t] for t in tokens]
    off = z["boundary_offsets"]
    return MapGT(has_map=z["has_map"][rows].copy(),
                 boundary=[z["boundary"][off[i]:off[i + 1]] for i in rows],
                 drivable=[_polygons(z, i) for i in rows], source=str(path))
