"""Rule-based meta-action labels (docs/data-format.md "Meta-actions") on hand-made pose sequences."""

import math

import numpy as np
import pytest
from pydantic import ValidationError

from llavida_core.data.meta_actions import MetaActionConfig, lateral_action, longitudinal_action, meta_actions


@pytest.mark.parametrize("deg,expected", [(0.0, "STRAIGHT"), (4.9, "STRAIGHT"), (-4.9, "STRAIGHT"),
                                          (5.0, "VEER_LEFT"), (-5.0, "VEER_RIGHT"), (19.9, "VEER_LEFT"),
                                          (20.0, "TURN_LEFT"), (-35.0, "TURN_RIGHT")])
def test_lateral_thresholds(deg, expected):
    assert lateral_action(math.radians(deg)) == expected


@pytest.mark.parametrize("v0,v1,expected", [(5.0, 5.2, "MAINTAIN"), (5.0, 5.25, "ACCELERATE"),
                                            (5.0, 4.75, "DECELERATE"), (5.0, 4.8, "MAINTAIN"),
                                            (0.6, 0.05, "BRAKE_TO_STOP"), (0.4, 0.05, "DECELERATE"),
                                            (3.0, 0.1, "DECELERATE"), (3.0, 0.09, "BRAKE_TO_STOP"),
                                            (0.0, 0.0, "MAINTAIN")])
def test_longitudinal_thresholds(v0, v1, expected):
    assert longitudinal_action(v0, v1) == expected


def test_extensions_off_by_default_and_named():
    assert lateral_action(0.0, lateral_left_m=3.0) == "STRAIGHT"
    assert longitudinal_action(1.0, 1.0, forward_m=-1.0) == "MAINTAIN"
    cfg = MetaActionConfig(change_lane=True, reverse=True)
    assert lateral_action(math.radians(8), lateral_left_m=3.0, cfg=cfg) == "CHANGE_LANE_LEFT"
    assert lateral_action(0.0, lateral_left_m=-2.6, cfg=cfg) == "CHANGE_LANE_RIGHT"
    assert lateral_action(math.radians(25), lateral_left_m=3.0, cfg=cfg) == "TURN_LEFT"
    assert longitudinal_action(1.0, 1.0, forward_m=-0.3, cfg=cfg) == "REVERSE"


def test_config_forbids_unknown_fields():
    with pytest.raises(ValidationError):
        MetaActionConfig(straight_deg=3)


def _track(yaw_deg_per_s=0.0, speeds=None, n=7):
    """Poses at 0, 0.5, ..., 3.0 s heading along global +x, turning at a constant rate."""
    t = np.arange(n) * 0.5
    yaw = np.radians(yaw_deg_per_s) * t
    speed = np.full(n, 5.0) if speeds is None else np.asarray(speeds, dtype=float)
    pos = np.cumsum(np.c_[np.cos(yaw), np.sin(yaw)] * speed[:, None] * 0.5, axis=0)
    return yaw, speed, pos


def test_per_interval_and_cumulative():
    # 8 deg/s left: each 1 s interval veers (8 deg), [0, 3] s turns (24 deg)
    yaw, speed, pos = _track(8.0)
    per, cum, mask = meta_actions(yaw, speed, pos, 7)
    assert [p[0] for p in per] == ["VEER_LEFT"] * 3
    assert [c[0] for c in cum] == ["VEER_LEFT", "VEER_LEFT", "TURN_LEFT"]
    assert mask == [1, 1, 1]


def test_braking_to_stop():
    speeds = [6.0, 5.0, 4.0, 2.5, 1.0, 0.3, 0.0]
    yaw, speed, pos = _track(0.0, speeds)
    per, cum, _ = meta_actions(yaw, speed, pos, 7)
    assert [p[1] for p in per] == ["DECELERATE", "DECELERATE", "BRAKE_TO_STOP"]
    assert [c[1] for c in cum] == ["DECELERATE", "DECELERATE", "BRAKE_TO_STOP"]


def test_masked_future_labels_from_available_poses():
    # the scene ends 1.5 s after the current keyframe: interval 2 has no pose, interval 1 ends early
    yaw, speed, pos = _track(0.0, [5.0, 5.5, 6.0, 6.5, 7.0, 7.5, 8.0])
    per, _, mask = meta_actions(yaw, speed, pos, 4)
    assert mask == [1, 0, 0]
    assert per[0] == ["STRAIGHT", "ACCELERATE"]
    assert per[1] == ["STRAIGHT", "ACCELERATE"]  # [1.0, 1.5] s: +0.5 m/s
    assert per[2] == per[1]  # nothing after 1.5 s: repeats the last label
    # the last keyframe of a scene: nothing to label
    per, _, mask = meta_actions(yaw, speed, pos, 1)
    assert mask == [0, 0, 0] and per == [["STRAIGHT", "MAINTAIN"]] * 3
