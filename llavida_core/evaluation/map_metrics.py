"""Map metrics of a set of plans: CCR (:mod:`.curb`), DAC and PDMS-nuScenes (:mod:`.pdms`).

Data in, numbers out: :func:`map_values` gives per-sample values, :func:`map_block` the ``map`` block of a
report (docs/metrics.md "Map metrics"). Samples without a map, or without a complete 3 s future (the
reference's ``fut_valid_flag``), are not scored; with no scored sample the block says ``no map``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from llavida_core.evaluation import curb, pdms

PARTS = ("nc", "dac", "ttc", "ep", "c")
NO_MAP = {"status": "no map"}


@dataclass
class MapGT:
    """Per-sample map GT in GT order: boundary lines (L, 20, 2) float32 BEV, already resampled as the
    reference does; drivable polygons ``[(exterior, [holes])]``; ``has_map`` false where none was read."""

    has_map: np.ndarray
    boundary: list = field(default_factory=list)
    drivable: list = field(default_factory=list)
    source: str = ""


@dataclass
class SampleMap:
    """One sample's map for a reward: its boundary lines (L, 20, 2) and its prepared drivable geometry."""

    boundary: np.ndarray
    drivable: object

    @classmethod
    def of(cls, map_gt: MapGT, i: int) -> SampleMap:
        return cls(map_gt.boundary[i], pdms.drivable_geometry(map_gt.drivable[i]))

    def curb_steps(self, pred, gt) -> np.ndarray:
        """(6,) the plan's boundary hits (GT-hit steps excluded), as CCR counts them."""
        return curb.curb_steps(pred, gt, curb.boundary_raster(self.boundary, resampled=True))

    def off_drivable_steps(self, pred) -> np.ndarray:
        """(6,) steps with an ego-box corner outside the drivable area (DAC's test, step by step)."""
        import shapely

        corners = pdms.box_corners(pred)  # (6, 4, 2)
        inside = shapely.intersects_xy(self.drivable, corners[..., 0].ravel(), corners[..., 1].ravel())
        return ~inside.reshape(corners.shape[:2]).all(axis=1)


def map_values(pred, gt, gt_mask, packed_uniad, map_gt: MapGT, rows: np.ndarray) -> dict[str, np.ndarray]:
    """Per-sample values for the scored rows ``rows`` (GT indices of ``pred``'s samples).

    Returns ``scored`` (M,) bool and, over the scored samples only, ``curb`` (S, 6) bool, ``dac`` (S,) bool,
    the PDMS parts and ``pdms`` (S,) in [0, 1], and ``index`` (S,) positions into ``pred``.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    mask = np.asarray(gt_mask, dtype=np.float64)
    scored = map_gt.has_map[rows] & mask.reshape(len(mask), -1).all(axis=1).astype(bool)
    index = np.flatnonzero(scored)
    out: dict[str, np.ndarray] = {"scored": scored, "index": index}
    if not len(index):
        return out
    lines = [map_gt.boundary[rows[i]] for i in index]
    out["curb"] = curb.curb_steps_many(pred[index], gt[index], lines)
    dac = compliance(pred[index], [map_gt.drivable[rows[i]] for i in index])
    parts = pdms.pdms_parts(pred[index], gt[index], mask[index], packed_uniad[index], dac)
    out.update({"dac": dac, **parts})
    return out


def compliance(pred: np.ndarray, drivable: list) -> np.ndarray:
    """(N,) DAC flags: all ego-box corners of every step on the sample's drivable polygons."""
    import shapely

    geoms = np.array([pdms.drivable_geometry(polygons) for polygons in drivable], dtype=object)
    corners = pdms.box_corners(pred).reshape(len(pred), -1, 2)
    per_corner = np.repeat(geoms, corners.shape[1])
    inside = shapely.intersects_xy(per_corner, corners[..., 0].ravel(), corners[..., 1].ravel())
    return inside.reshape(len(pred), -1).all(axis=1)


def map_block(values: dict[str, np.ndarray]) -> dict:
    """``{"status", "ccr": {1s, 2s, 3s, avg} (%), "dac" (%), "pdms", "pdms_parts", "samples"}`` or NO_MAP."""
    if "curb" not in values:
        return dict(NO_MAP)
    return {
        "status": "ok",
        "ccr": curb.ccr(values["curb"]),
        "dac": pdms.mean_percent(values["dac"]),
        "pdms": pdms.mean_percent(values["pdms"]),
        "pdms_parts": {k: pdms.mean_percent(values[k]) for k in PARTS},
        "samples": int(len(values["index"])),
    }
