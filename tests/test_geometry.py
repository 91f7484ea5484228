"""Frames, yaw convention and quaternions (llavida_core.geometry) against pyquaternion and hand-made poses."""

import math

import numpy as np
import pytest
from pyquaternion import Quaternion

from llavida_core import geometry as g


def _yaw_q(yaw):
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def test_quat_to_rotmat_matches_pyquaternion():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        np.testing.assert_allclose(g.quat_to_rotmat(q), Quaternion(q).rotation_matrix, atol=1e-12)


def test_rotation_to_quat_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        np.testing.assert_allclose(g.rotation_to_quat(g.quat_to_rotmat(q)), q, atol=1e-9)


def test_nuscenes_lidar_frame_is_x_right_y_forward():
    # ego heading north (global +y); LIDAR_TOP yawed -90 deg in the ego frame, 0.94 m ahead of the rear axle
    ego_pose = {"translation": [100.0, 200.0, 0.0], "rotation": _yaw_q(math.pi / 2)}
    lidar = {"translation": [0.94, 0.0, 1.84], "rotation": _yaw_q(-math.pi / 2)}
    g2b = g.global2bev(ego_pose, lidar)
    # a point 10 m ahead of the sensor (north) and 3 m to its right (east)
    sensor_global = np.array([100.0, 200.94, 1.84])
    p = sensor_global + [3.0, 10.0, 0.0]
    np.testing.assert_allclose(g.points_global_to_bev(p, g2b), [3.0, 10.0], atol=1e-9)
    # the sensor origin itself is (0, 0)
    np.testing.assert_allclose(g.points_global_to_bev(sensor_global, g2b), [0.0, 0.0], atol=1e-9)
    # a velocity eastwards is +x in BEV
    np.testing.assert_allclose(g.vectors_global_to_bev([5.0, 0.0, 0.0], g2b), [5.0, 0.0], atol=1e-9)


def test_bev_yaw_zero_along_y_ccw_positive():
    ego_pose = {"translation": [0.0, 0.0, 0.0], "rotation": _yaw_q(0.0)}  # ego facing east
    lidar = {"translation": [0.0, 0.0, 0.0], "rotation": _yaw_q(-math.pi / 2)}
    g2b = g.global2bev(ego_pose, lidar)
    # a box facing east (the same way as the ego) has BEV yaw 0; facing north (to the ego's left) +pi/2
    assert g.box_yaw_global_to_bev(_yaw_q(0.0), g2b) == pytest.approx(0.0, abs=1e-12)
    assert g.box_yaw_global_to_bev(_yaw_q(math.pi / 2), g2b) == pytest.approx(math.pi / 2, abs=1e-12)
    assert g.box_yaw_global_to_bev(_yaw_q(-math.pi / 2), g2b) == pytest.approx(-math.pi / 2, abs=1e-12)
    assert g.heading_to_yaw_bev([-1.0, 0.0]) == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(g.yaw_bev_to_heading(math.pi / 2), [-1.0, 0.0], atol=1e-12)


def test_rigid_compose_inverse():
    rng = np.random.default_rng(2)
    q = rng.normal(size=4)
    a = g.Rigid(g.quat_to_rotmat(q), rng.normal(size=3))
    b = g.Rigid(g.quat_to_rotmat(rng.normal(size=4)), rng.normal(size=3))
    p = rng.normal(size=(5, 3))
    np.testing.assert_allclose(a.compose(b).apply(p), a.apply(b.apply(p)), atol=1e-12)
    np.testing.assert_allclose(a.inverse().apply(a.apply(p)), p, atol=1e-12)


def test_yaw_from_quat_and_wrap():
    assert g.yaw_from_quat(_yaw_q(2.0)) == pytest.approx(2.0)
    assert g.wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
