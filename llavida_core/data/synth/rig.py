"""The nuScenes sensor rig (Renault Zoe): six cameras and LIDAR_TOP, with the real mounting.

Ego frame (nuScenes): origin at the rear axle on the ground, x forward, y left, z up.
Camera frame: z forward (optical axis), x right, y down. LIDAR_TOP frame: x right, y forward, z up
(a -90 deg yaw from the ego frame), which is the project's BEV frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from llavida_core.geometry import rotation_to_quat

# Renault Zoe: wheelbase and the box the occupancy metric uses (docs/metrics.md "What is computed").
WHEELBASE_M = 2.588
EGO_LENGTH_M = 4.084
EGO_WIDTH_M = 1.85
# Box centre ahead of the rear axle: LIDAR_TOP x (0.94 m) plus the metric's 0.5 m shift.
EGO_CENTRE_AHEAD_M = 1.44
# Steering-wheel ratio of the Zoe, to turn the road-wheel angle into CAN `steering` degrees.
STEERING_RATIO = 15.0

FULL_WIDTH, FULL_HEIGHT = 1600, 900


@dataclass(frozen=True)
class Camera:
    channel: str
    yaw_deg: float  # optical axis yaw in the ego frame, left positive
    translation: tuple[float, float, float]  # ego frame, metres
    fx: float  # at 1600 x 900
    cx: float
    cy: float


# Values rounded from v1.0-mini's calibrated_sensor table (pitch and roll of a few tenths of a degree dropped).
CAMERAS: tuple[Camera, ...] = (
    Camera("CAM_FRONT", 0.0, (1.70, 0.016, 1.511), 1266.4, 816.3, 491.5),
    Camera("CAM_FRONT_RIGHT", -55.0, (1.551, -0.493, 1.496), 1260.8, 808.0, 495.3),
    Camera("CAM_FRONT_LEFT", 55.0, (1.524, 0.495, 1.510), 1272.6, 826.6, 479.8),
    Camera("CAM_BACK", 180.0, (0.028, 0.003, 1.579), 809.2, 829.2, 481.8),
    Camera("CAM_BACK_LEFT", 110.0, (1.036, 0.485, 1.591), 1256.7, 817.8, 451.9),
    Camera("CAM_BACK_RIGHT", -110.0, (1.015, -0.481, 1.562), 1259.5, 807.3, 501.2),
)
CAMERA_CHANNELS = tuple(c.channel for c in CAMERAS)
LIDAR_CHANNEL = "LIDAR_TOP"
LIDAR_TRANSLATION = (0.943713, 0.0, 1.84023)
LIDAR_YAW_DEG = -90.0


def yaw_quaternion(yaw: float) -> np.ndarray:
    """Quaternion (w, x, y, z) of a rotation by ``yaw`` radians about +z."""
    return np.array([math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)])


# Rotation matrix -> quaternion: the one implementation in llavida_core.geometry.
matrix_to_quaternion = rotation_to_quat


# Camera axes expressed in the ego frame: x_cam = -y_ego, y_cam = -z_ego, z_cam = +x_ego.
_CAM_BASE = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def camera_rotation(cam: Camera) -> np.ndarray:
    """sensor -> ego rotation matrix of a camera."""
    return _rot_z(math.radians(cam.yaw_deg)) @ _CAM_BASE


def lidar_rotation() -> np.ndarray:
    """sensor -> ego rotation of LIDAR_TOP: lidar x = ego -y (right), lidar y = ego x (forward)."""
    return _rot_z(math.radians(LIDAR_YAW_DEG))


def intrinsics(cam: Camera, width: int, height: int) -> np.ndarray:
    """The 3x3 camera matrix scaled from 1600 x 900 to ``width`` x ``height``."""
    sx, sy = width / FULL_WIDTH, height / FULL_HEIGHT
    return np.array([[cam.fx * sx, 0.0, cam.cx * sx], [0.0, cam.fx * sy, cam.cy * sy], [0.0, 0.0, 1.0]])


def parse_image_size(text: str) -> tuple[int, int]:
    """'320x180' -> (320, 180); ValueError on anything else."""
    parts = str(text).lower().split("x")
    if len(parts) != 2:
        raise ValueError(text)
    width, height = int(parts[0]), int(parts[1])
    if not (16 <= width <= 1600 and 9 <= height <= 900):
        raise ValueError(text)
    return width, height
