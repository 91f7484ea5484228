"""Frames and transforms: global -> ego -> BEV, yaw, quaternions. The one geometry module.

Frames (docs/metrics.md "The frame"):

* ``global``: the nuScenes map frame (x east, y north, z up); annotation and ego-pose translations live here.
* ``ego``: the ego-pose frame of a sample_data (x forward, y left, z up; origin at the rear axle).
* ``lidar``: the LIDAR_TOP sensor frame (x right, y forward, z up on nuScenes).
* ``bev``: the *current keyframe's* LIDAR_TOP frame with z dropped: x lateral (positive right), y forward,
  metres. Yaw in BEV is 0 along +y, counter-clockwise positive.

A :class:`Rigid` maps points of its source frame into its target frame: ``p_target = R @ p_source + t``.
Names say the frames: ``ego2global`` maps ego points to global points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


# ---------------------------------------------------------------- quaternions (w, x, y, z)
def quat_to_rotmat(q_wxyz) -> np.ndarray:
    """Rotation matrix of a (normalised here) quaternion ``(w, x, y, z)``; works on ``(..., 4)`` arrays."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3), dtype=np.float64)
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - z * w)
    r[..., 0, 2] = 2 * (x * z + y * w)
    r[..., 1, 0] = 2 * (x * y + z * w)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - x * w)
    r[..., 2, 0] = 2 * (x * z - y * w)
    r[..., 2, 1] = 2 * (y * z + x * w)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def yaw_from_quat(q_wxyz) -> np.ndarray:
    """Heading of the rotated x-axis about z, in the parent frame (0 along +x, CCW): nuScenes' yaw."""
    r = quat_to_rotmat(q_wxyz)
    return np.arctan2(r[..., 1, 0], r[..., 0, 0])


def wrap_angle(a):
    """Wrap radians into [-pi, pi)."""
    return (np.asarray(a, dtype=np.float64) + np.pi) % (2 * np.pi) - np.pi


# ---------------------------------------------------------------- rigid transforms
@dataclass(frozen=True)
class Rigid:
    """``p_target = rotation @ p_source + translation`` (3-D)."""

    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)

    @classmethod
    def from_record(cls, record: dict) -> Rigid:
        """From a nuScenes ``ego_pose`` / ``calibrated_sensor`` record (translation + rotation wxyz)."""
        return cls(quat_to_rotmat(record["rotation"]), np.asarray(record["translation"], dtype=np.float64))

    def apply(self, points) -> np.ndarray:
        """Map ``(..., 3)`` points of the source frame into the target frame."""
        return np.asarray(points, dtype=np.float64) @ self.rotation.T + self.translation

    def rotate(self, vectors) -> np.ndarray:
        """Rotate ``(..., 3)`` free vectors (velocities, headings): no translation."""
        return np.asarray(vectors, dtype=np.float64) @ self.rotation.T

    def compose(self, inner: Rigid) -> Rigid:
        """``self ∘ inner``: first ``inner``, then ``self``."""
        return Rigid(self.rotation @ inner.rotation, self.rotation @ inner.translation + self.translation)

    def inverse(self) -> Rigid:
        rt = self.rotation.T
        return Rigid(rt, -rt @ self.translation)


def lidar2global(ego_pose: dict, lidar_calib: dict) -> Rigid:
    """LIDAR_TOP frame -> global frame: ``ego2global ∘ lidar2ego`` of one LIDAR_TOP sample_data."""
    return Rigid.from_record(ego_pose).compose(Rigid.from_record(lidar_calib))


def global2bev(ego_pose: dict, lidar_calib: dict) -> Rigid:
    """Global frame -> the keyframe's BEV (LIDAR_TOP) frame; take ``[..., :2]`` of its output."""
    return lidar2global(ego_pose, lidar_calib).inverse()


def points_global_to_bev(points_global, g2b: Rigid) -> np.ndarray:
    """``(..., 3)`` global points -> ``(..., 2)`` BEV points (z dropped after the 3-D transform)."""
    return g2b.apply(points_global)[..., :2]


def vectors_global_to_bev(vectors_global, g2b: Rigid) -> np.ndarray:
    """``(..., 3)`` global vectors (e.g. absolute velocities) -> ``(..., 2)`` in BEV."""
    return g2b.rotate(vectors_global)[..., :2]


def heading_to_yaw_bev(heading_bev) -> np.ndarray:
    """BEV direction vectors ``(..., 2)`` -> BEV yaw (0 along +y, CCW positive)."""
    h = np.asarray(heading_bev, dtype=np.float64)
    return np.arctan2(-h[..., 0], h[..., 1])


def yaw_bev_to_heading(yaw_bev) -> np.ndarray:
    """BEV yaw -> unit direction ``(..., 2)`` in BEV (inverse of :func:`heading_to_yaw_bev`)."""
    y = np.asarray(yaw_bev, dtype=np.float64)
    return np.stack([-np.sin(y), np.cos(y)], axis=-1)


def box_yaw_global_to_bev(rotation_global_wxyz, g2b: Rigid) -> np.ndarray:
    """Yaw in BEV of boxes whose orientation (x-axis = box forward) is given as global quaternions."""
    forward_global = quat_to_rotmat(rotation_global_wxyz)[..., :, 0]
    return heading_to_yaw_bev(vectors_global_to_bev(forward_global, g2b))


def rotation_to_quat(r) -> np.ndarray:
    """Rotation matrix -> quaternion ``(w, x, y, z)`` with w >= 0 (Shepperd's method)."""
    r = np.asarray(r, dtype=np.float64)
    tr = np.trace(r)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    return -q if q[0] < 0 else q
