"""Meta-action labels from ego poses (paper appendix A.1; the gaps filled as docs/data-format.md "Meta-actions" says).

Three 1-second windows after the current keyframe. ``meta_actions`` label each interval [k, k+1] s (the training
labels); ``meta_actions_cumulative`` label [0, k+1] s with the same thresholds (for reasoning verification).

* Lateral from the signed yaw change over the window, left positive: ``|dpsi| < 5 deg`` STRAIGHT,
  ``5-20 deg`` VEER_*, ``>= 20 deg`` TURN_*.
* Longitudinal from the speeds at the window ends, ``dv = v_end - v_start``: BRAKE_TO_STOP if
  ``v_end < 0.1`` and ``dv <= -0.5``; else DECELERATE if ``dv <= -0.25``; ACCELERATE if ``dv >= +0.25``; else
  MAINTAIN.
* Named extensions, off by default: CHANGE_LANE_* (lateral displacement >= 2.5 m in the window-start heading
  frame with ``|dpsi| < 20 deg``), REVERSE (forward displacement < -0.2 m).

Masked future (end of scene): a window whose end keyframe does not exist is labelled over the poses it has
(start .. last keyframe) and its mask is 0; a window with no pose after its start repeats the previous
window's label (STRAIGHT / MAINTAIN for the first), mask 0.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

STEPS_PER_INTERVAL = 2  # keyframes at 2 Hz, meta-actions at 1 Hz
N_INTERVALS = 3


class MetaActionConfig(BaseModel):
    """Every threshold of the rule-based labeller (recorded in DS/metadata.json ``thresholds``)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    straight_max_deg: float = Field(5.0, ge=0, le=180)
    turn_min_deg: float = Field(20.0, ge=0, le=180)
    stop_speed_mps: float = Field(0.1, ge=0, le=100)
    brake_to_stop_dv_mps: float = Field(-0.5, ge=-100, le=0)
    decelerate_dv_mps: float = Field(-0.25, ge=-100, le=0)
    accelerate_dv_mps: float = Field(0.25, ge=0, le=100)
    change_lane: bool = False  # named extension
    change_lane_min_m: float = Field(2.5, ge=0, le=100)
    reverse: bool = False  # named extension
    reverse_max_forward_m: float = Field(-0.2, ge=-100, le=0)


def lateral_action(dpsi_rad: float, lateral_left_m: float = 0.0, cfg: MetaActionConfig | None = None) -> str:
    cfg = cfg or MetaActionConfig()
    deg = math.degrees(dpsi_rad)
    side = "LEFT" if deg > 0 else "RIGHT"
    if abs(deg) >= cfg.turn_min_deg:
        return f"TURN_{side}"
    if cfg.change_lane and abs(lateral_left_m) >= cfg.change_lane_min_m:
        return "CHANGE_LANE_LEFT" if lateral_left_m > 0 else "CHANGE_LANE_RIGHT"
    if abs(deg) < cfg.straight_max_deg:
        return "STRAIGHT"
    return f"VEER_{side}"


def longitudinal_action(v_start: float, v_end: float, forward_m: float = 0.0,
                        cfg: MetaActionConfig | None = None) -> str:
    cfg = cfg or MetaActionConfig()
    if cfg.reverse and forward_m < cfg.reverse_max_forward_m:
        return "REVERSE"
    dv = v_end - v_start
    if v_end < cfg.stop_speed_mps and dv <= cfg.brake_to_stop_dv_mps:
        return "BRAKE_TO_STOP"
    if dv <= cfg.decelerate_dv_mps:
        return "DECELERATE"
    if dv >= cfg.accelerate_dv_mps:
        return "ACCELERATE"
    return "MAINTAIN"


def label_window(a: int, b: int, yaw_global: np.ndarray, speed: np.ndarray, pos_global: np.ndarray,
                 cfg: MetaActionConfig) -> tuple[str, str]:
    """Label the window between keyframe indices ``a`` and ``b`` of the given arrays."""
    dpsi = float((yaw_global[b] - yaw_global[a] + np.pi) % (2 * np.pi) - np.pi)
    d = np.asarray(pos_global[b], dtype=np.float64) - np.asarray(pos_global[a], dtype=np.float64)
    c, s = math.cos(yaw_global[a]), math.sin(yaw_global[a])
    forward, left = d[0] * c + d[1] * s, -d[0] * s + d[1] * c  # in the window-start ego frame
    return (lateral_action(dpsi, left, cfg), longitudinal_action(float(speed[a]), float(speed[b]), forward, cfg))


def meta_actions(yaw_global, speed, pos_global, n_valid: int, cfg: MetaActionConfig | None = None):
    """Labels for one keyframe.

    ``yaw_global`` (7,), ``speed`` (7,), ``pos_global`` (7, 2): the current keyframe (index 0) and the six
    after it; only the first ``n_valid`` entries exist (1..7). Returns ``(per_interval, cumulative, mask)``:
    two lists of three ``[LAT, LON]`` and a list of three 0/1 (1 = the window is fully observed; the same
    mask serves both, since window k of both kinds ends at the same keyframe).
    """
    cfg = cfg or MetaActionConfig()
    last = n_valid - 1
    per, cum, mask = [], [], []
    prev_per = prev_cum = ["STRAIGHT", "MAINTAIN"]
    for k in range(N_INTERVALS):
        a, b = k * STEPS_PER_INTERVAL, (k + 1) * STEPS_PER_INTERVAL
        mask.append(1 if b <= last else 0)
        b_avail = min(b, last)
        if b_avail > a:
            prev_per = list(label_window(a, b_avail, yaw_global, speed, pos_global, cfg))
        if b_avail > 0:
            prev_cum = list(label_window(0, b_avail, yaw_global, speed, pos_global, cfg))
        per.append(list(prev_per))
        cum.append(list(prev_cum))
    return per, cum, mask
