"""BEV occupancy maps of the future steps (docs/metrics.md "Making the maps"), rasterised with numpy.

Grid: [-50, 50] m on both axes at 0.5 m, 200 x 200. UniAD layout: row i at y = -49.75 + 0.5 i (forward),
column j at x = -49.75 + 0.5 j (right). A cell is set iff its centre lies inside (or on the edge of) the
object's rotated footprint (width across, length along its yaw). The stored ST-P3 map is the same raster with
its rows reversed.
"""

from __future__ import annotations

import numpy as np

GRID = 200
RESOLUTION_M = 0.5
FIRST_CENTRE_M = -49.75
UNIAD_PREFIXES = ("vehicle.",)
STP3_PREFIXES = ("vehicle.", "human.pedestrian.")


def cell_centres() -> np.ndarray:
    """(200,) cell-centre coordinates, the same on both axes."""
    return FIRST_CENTRE_M + RESOLUTION_M * np.arange(GRID)


def rasterise(map_index, centres_bev, widths, lengths, yaws_bev, n_maps: int) -> np.ndarray:
    """Rasterise rotated boxes into ``n_maps`` bool maps (UniAD layout).

    ``map_index`` (N,) says which map each box goes into; ``centres_bev`` (N, 2); ``widths`` / ``lengths`` (N,);
    ``yaws_bev`` (N,) (0 along +y, CCW). Each box tests only the cells of a square window around it; boxes are
    grouped by window size so one group is one batch of numpy operations.
    """
    out = np.zeros((n_maps, GRID, GRID), dtype=bool)
    map_index = np.asarray(map_index, dtype=np.int64).reshape(-1)
    if map_index.size == 0:
        return out
    centres = np.asarray(centres_bev, dtype=np.float64).reshape(-1, 2)
    half_w = 0.5 * np.asarray(widths, dtype=np.float64).reshape(-1)
    half_l = 0.5 * np.asarray(lengths, dtype=np.float64).reshape(-1)
    yaw = np.asarray(yaws_bev, dtype=np.float64).reshape(-1)
    # heading (along) and its perpendicular (across) in BEV
    hx, hy = -np.sin(yaw), np.cos(yaw)
    radius = np.hypot(half_w, half_l)
    col_c = np.rint((centres[:, 0] - FIRST_CENTRE_M) / RESOLUTION_M).astype(np.int64)
    row_c = np.rint((centres[:, 1] - FIRST_CENTRE_M) / RESOLUTION_M).astype(np.int64)
    reach = np.ceil(radius / RESOLUTION_M).astype(np.int64) + 1
    # skip boxes entirely off the grid
    keep = (col_c + reach >= 0) & (col_c - reach < GRID) & (row_c + reach >= 0) & (row_c - reach < GRID)
    flat = out.reshape(-1)
    for r in np.unique(reach[keep]):
        sel = np.flatnonzero(keep & (reach == r))
        offs = np.arange(-r, r + 1)
        cols = col_c[sel, None] + offs  # (n, W)
        rows = row_c[sel, None] + offs
        dx = FIRST_CENTRE_M + RESOLUTION_M * cols - centres[sel, 0:1]  # (n, W)
        dy = FIRST_CENTRE_M + RESOLUTION_M * rows - centres[sel, 1:2]
        hxs, hys = hx[sel, None, None], hy[sel, None, None]
        along = dx[:, None, :] * hxs + dy[:, :, None] * hys  # (n, rows W, cols W)
        across = dx[:, None, :] * hys - dy[:, :, None] * hxs
        inside = (np.abs(along) <= half_l[sel, None, None]) & (np.abs(across) <= half_w[sel, None, None])
        inside &= ((rows >= 0) & (rows < GRID))[:, :, None] & ((cols >= 0) & (cols < GRID))[:, None, :]
        n, rr, cc = np.nonzero(inside)
        flat[map_index[sel[n]] * (GRID * GRID) + rows[n, rr] * GRID + cols[n, cc]] = True
    return out


def to_stp3_layout(uniad_maps: np.ndarray) -> np.ndarray:
    """UniAD-layout maps -> stored ST-P3 layout (rows reversed: row 0 at y = +49.75 m)."""
    return np.ascontiguousarray(uniad_maps[..., ::-1, :])


def category_mask(categories, prefixes) -> np.ndarray:
    return np.array([any(c.startswith(p) for p in prefixes) for c in categories], dtype=bool)


def pack(maps: np.ndarray) -> np.ndarray:
    """Bool (..., 200, 200) -> uint8 (..., 200, 25), the stored form."""
    return np.packbits(maps, axis=-1)


def unpack(packed: np.ndarray) -> np.ndarray:
    return np.unpackbits(packed, axis=-1, count=GRID).astype(bool)
