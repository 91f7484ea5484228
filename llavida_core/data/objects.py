"""Objects of a keyframe from the annotations (the ``gt`` perception provider's work) and their serialisation.

Everything is expressed in the *current* keyframe's BEV frame: position (box centre), absolute velocity (the
devkit's ``box_velocity`` rule, rotated), yaw (0 along +y, CCW), size (w, l, h), the instance's positions at the
four previous and six next keyframes with masks.

By default only categories of the ten nuScenes detection classes are objects, so the ``gt`` provider (training)
and the BEVFormer provider (evaluation) describe the same kinds of things.
"""

from __future__ import annotations

import numpy as np

from llavida_core.data.ego import FUTURE_STEPS, HISTORY_STEPS
from llavida_core.data.nuscenes_reader import SceneData
from llavida_core.detections import CATEGORY_TO_DETECTION_NAME
from llavida_core.geometry import box_yaw_global_to_bev, points_global_to_bev, vectors_global_to_bev
from llavida_core.perception import ObjectState

# nuScenes category -> detection class (one table, shared with the detection reader).
DETECTION_CLASS = CATEGORY_TO_DETECTION_NAME


def short_class(category: str) -> str:
    """Class used in prompts: the detection class, else the category's last part (e.g. ``ambulance``)."""
    return DETECTION_CLASS.get(category, category.split(".")[-1])


def gt_objects(scene: SceneData, index: int, *, all_categories: bool = False) -> list[ObjectState]:
    """All annotated objects of keyframe ``index`` of ``scene``, in its BEV frame, with history and future."""
    anns = scene.anns
    rows = anns.by_kf[index]
    if not all_categories:
        if "detection" not in anns.category_masks:
            anns.category_masks["detection"] = np.array([c in DETECTION_CLASS for c in anns.category], dtype=bool)
        rows = rows[anns.category_masks["detection"][rows]]
    if len(rows) == 0:
        return []
    g2b = scene.keyframes[index].lidar2global.inverse()
    pos = points_global_to_bev(anns.translation[rows], g2b)
    vel = vectors_global_to_bev(np.nan_to_num(anns.velocity[rows], nan=0.0), g2b)
    yaw = box_yaw_global_to_bev(anns.rotation[rows], g2b)
    # history (-4..-1) and future (+1..+6) rows of the same instance, -1 where absent
    offsets = np.r_[np.arange(-HISTORY_STEPS, 0), np.arange(1, FUTURE_STEPS + 1)] + index
    inside = (offsets >= 0) & (offsets < len(scene.keyframes))
    other = np.full((len(rows), len(offsets)), -1, dtype=np.int64)
    other[:, inside] = anns.track[anns.instance_index[rows]][:, offsets[inside]]
    mask = (other >= 0).astype(np.float64)
    track_bev = points_global_to_bev(anns.translation[np.maximum(other, 0)], g2b) * mask[..., None]
    out = []
    for n, r in enumerate(rows):
        out.append(ObjectState(
            track_id=anns.instance[r], category=anns.category[r], cls=short_class(anns.category[r]),
            position_bev=pos[n], velocity_bev=vel[n], yaw_bev=float(yaw[n]), size_wlh=anns.size[r].copy(),
            history_bev=track_bev[n, :HISTORY_STEPS], history_mask=mask[n, :HISTORY_STEPS],
            future_bev=track_bev[n, HISTORY_STEPS:], future_mask=mask[n, HISTORY_STEPS:]))
    return out


def rounded(values, nd: int = 6):
    """Nested lists of floats rounded to ``nd`` decimals (``-0.0`` normalised), for byte-stable JSON."""
    a = np.asarray(values, dtype=np.float64)
    lst = a.tolist()
    if a.ndim == 0:
        return round(lst, nd) + 0.0  # + 0.0 turns -0.0 into 0.0
    if a.ndim == 1:
        return [round(x, nd) + 0.0 for x in lst]
    if a.ndim == 2:
        return [[round(x, nd) + 0.0 for x in row] for row in lst]
    return [rounded(v, nd) for v in a]


def object_record(o: ObjectState) -> dict:
    """An :class:`ObjectState` as a record dict (DS/records schema)."""
    rec = {"track_id": o.track_id, "category": o.category, "cls": o.cls,
           "position": rounded(o.position_bev), "velocity": rounded(o.velocity_bev), "yaw": rounded(o.yaw_bev),
           "size": rounded(o.size_wlh), "history": rounded(o.history_bev), "history_mask": rounded(o.history_mask, 1),
           "future": rounded(o.future_bev) if o.future_bev is not None else None,
           "future_mask": rounded(o.future_mask, 1) if o.future_mask is not None else None}
    if o.score != 1.0:
        rec["score"] = rounded(o.score, 4)
    return rec


def occupancy_boxes(scene: SceneData, index: int, prefixes) -> tuple[np.ndarray, ...]:
    """Boxes of the six future keyframes of ``index`` in its BEV frame, for :func:`occupancy.rasterise`.

    Returns ``(step (N,) 0..5, centres (N, 2), widths, lengths, yaws)``; steps past the scene end have none.
    """
    anns = scene.anns
    g2b = scene.keyframes[index].lidar2global.inverse()
    key = tuple(prefixes)
    if key not in anns.category_masks:
        anns.category_masks[key] = np.array([c.startswith(key) for c in anns.category], dtype=bool)
    wanted = anns.category_masks[key]
    steps, rows = [], []
    for k in range(1, FUTURE_STEPS + 1):
        j = index + k
        if j >= len(scene.keyframes):
            break
        sel = anns.by_kf[j][wanted[anns.by_kf[j]]]
        rows.append(sel)
        steps.append(np.full(len(sel), k - 1, dtype=np.int64))
    rows = np.concatenate(rows) if rows else np.zeros(0, dtype=np.int64)
    steps = np.concatenate(steps) if steps else np.zeros(0, dtype=np.int64)
    if len(rows) == 0:
        z = np.zeros(0)
        return np.zeros(0, dtype=np.int64), np.zeros((0, 2)), z, z, z
    centres = points_global_to_bev(anns.translation[rows], g2b)
    yaws = box_yaw_global_to_bev(anns.rotation[rows], g2b)
    return (steps, centres, anns.size[rows, 0], anns.size[rows, 1], yaws)
