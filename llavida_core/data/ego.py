"""Ego quantities of a keyframe: BEV history / future with masks, speed / acceleration / yaw rate, mission goal.

Positions are those of the LIDAR_TOP sensor (``ego_pose`` ∘ ``calibrated_sensor`` of each keyframe's
LIDAR_TOP sample_data) in the current keyframe's BEV frame: the VAD / UniAD convention of the published GT.

Speed, acceleration and yaw rate come from the CAN bus ``pose`` messages when the dataroot has them
(the last message at or before the keyframe: ``vel[0]``, ``accel[0]``, ``rotation_rate[2]``), else from
the ego poses of the scene's LIDAR_TOP sample_data (sweeps included, 20 Hz on nuScenes) by central finite
differences. Meta-action speeds always come from poses (docs/data-format.md "Meta-actions").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from llavida_core.errors import UserError
from llavida_core.geometry import Rigid
from llavida_core.guard import MAX_ACCEL_MPS2, MAX_SPEED_MPS, MAX_YAW_RATE_RADPS, check_numbers, is_int

HISTORY_STEPS = 4  # -2.0, -1.5, -1.0, -0.5 s
FUTURE_STEPS = 6  # +0.5 ... +3.0 s
MISSION_GOALS = ("LEFT", "RIGHT", "FORWARD")
MISSION_TEXT = {"LEFT": "turn left", "RIGHT": "turn right", "FORWARD": "go straight"}


@dataclass
class PoseTrack:
    """Time-sorted ego poses of one scene (all LIDAR_TOP sample_data, keyframes and sweeps)."""

    t: np.ndarray  # (M,) seconds
    pos_global: np.ndarray  # (M, 2) ego_pose translation x, y
    yaw_global: np.ndarray  # (M,)

    def _nearest(self, t: float) -> int:
        i = int(np.clip(np.searchsorted(self.t, t), 0, len(self.t) - 1))
        if i > 0 and abs(self.t[i - 1] - t) <= abs(self.t[i] - t):
            i -= 1
        return i

    def _pair(self, t: float, half_window_s: float) -> tuple[int, int]:
        """Indices of the poses nearest ``t - h`` and ``t + h``; widened to the neighbours when they coincide."""
        i0, i1 = self._nearest(t - half_window_s), self._nearest(t + half_window_s)
        if i0 == i1:
            i0, i1 = max(i0 - 1, 0), min(i1 + 1, len(self.t) - 1)
        return i0, i1

    def speed(self, t: float, half_window_s: float = 0.05) -> float:
        i0, i1 = self._pair(t, half_window_s)
        if i0 == i1:
            return 0.0
        return float(np.hypot(*(self.pos_global[i1] - self.pos_global[i0])) / (self.t[i1] - self.t[i0]))

    def yaw_rate(self, t: float, half_window_s: float = 0.05) -> float:
        i0, i1 = self._pair(t, half_window_s)
        if i0 == i1:
            return 0.0
        d = (self.yaw_global[i1] - self.yaw_global[i0] + np.pi) % (2 * np.pi) - np.pi
        return float(d / (self.t[i1] - self.t[i0]))

    def acceleration(self, t: float, half_window_s: float = 0.5) -> float:
        i0, i1 = self._pair(t, half_window_s)
        if i0 == i1:
            return 0.0
        t0, t1 = float(self.t[i0]), float(self.t[i1])
        return (self.speed(t1) - self.speed(t0)) / (t1 - t0)


@dataclass
class CanPoses:
    """CAN bus ``pose`` messages of one scene (50 Hz on nuScenes)."""

    utime: np.ndarray  # (M,) microseconds
    vel: np.ndarray  # (M, 3) ego frame
    accel: np.ndarray  # (M, 3)
    rotation_rate: np.ndarray  # (M, 3)

    @classmethod
    def from_messages(cls, messages: list[dict], where: str = "CAN bus pose messages") -> CanPoses | None:
        """The messages as arrays; a message that is not physical (NaN, text, 1e300 m/s) is a UserError."""
        if not isinstance(messages, list):
            raise UserError(f"{where}: expected a list of pose messages, got {type(messages).__name__}")
        if not messages:
            return None
        for i, m in enumerate(messages):
            _check_message(m, f"{where}: message {i}")
        msgs = sorted(messages, key=lambda m: m["utime"])
        return cls(np.array([m["utime"] for m in msgs], dtype=np.int64),
                   np.array([m["vel"] for m in msgs], dtype=np.float64),
                   np.array([m["accel"] for m in msgs], dtype=np.float64),
                   np.array([m["rotation_rate"] for m in msgs], dtype=np.float64))

    def state(self, timestamp_us: int) -> tuple[float, float, float]:
        """(speed, acceleration, yaw rate) of the last message at or before ``timestamp_us`` (else the first)."""
        i = max(int(np.searchsorted(self.utime, timestamp_us, side="right")) - 1, 0)
        return float(self.vel[i, 0]), float(self.accel[i, 0]), float(self.rotation_rate[i, 2])


CAN_BOUNDS = (("vel", MAX_SPEED_MPS), ("accel", MAX_ACCEL_MPS2), ("rotation_rate", MAX_YAW_RATE_RADPS))


def _check_message(message, where: str) -> None:
    if not isinstance(message, dict):
        raise UserError(f"{where}: expected an object, got {type(message).__name__}")
    if not is_int(message.get("utime")):
        raise UserError(f"{where} utime is {message.get('utime')!r}: expected an integer (microseconds)")
    for name, bound in CAN_BOUNDS:
        check_numbers(message.get(name), (3,), f"{where} (utime {message['utime']}) {name}", bound=bound)


def check_state(speed: float, acceleration: float, yaw_rate: float, where: str) -> None:
    """An ego state beyond the physical bounds (from poses: two poses a microsecond apart) is refused."""
    for name, value, bound in (("speed", speed, MAX_SPEED_MPS), ("acceleration", acceleration, MAX_ACCEL_MPS2),
                               ("yaw rate", yaw_rate, MAX_YAW_RATE_RADPS)):
        if not abs(value) <= bound:  # NaN fails too
            raise UserError(f"{where}: ego {name} {value:.4g} is beyond the physical bound {bound:g}")


def relative_positions_bev(lidar2global: list[Rigid], index: int, offsets) -> tuple[np.ndarray, np.ndarray]:
    """Sensor origins of keyframes ``index + o`` (o in ``offsets``) in keyframe ``index``'s BEV frame.

    Returns ``(positions (n, 2), valid (n,))``; positions of missing keyframes are 0.0.
    """
    g2b = lidar2global[index].inverse()
    out = np.zeros((len(offsets), 2), dtype=np.float64)
    valid = np.zeros(len(offsets), dtype=np.float64)
    for n, o in enumerate(offsets):
        j = index + o
        if 0 <= j < len(lidar2global):
            out[n] = g2b.apply(lidar2global[j].translation)[:2]
            valid[n] = 1.0
    return out, valid


def ego_future(lidar2global: list[Rigid], index: int) -> tuple[np.ndarray, np.ndarray]:
    """(6, 2) future waypoints in BEV and their (6, 2) mask (masked entries hold 0.0)."""
    pos, valid = relative_positions_bev(lidar2global, index, range(1, FUTURE_STEPS + 1))
    return pos, np.repeat(valid[:, None], 2, axis=1)


def ego_history(lidar2global: list[Rigid], index: int) -> tuple[np.ndarray, np.ndarray]:
    """(4, 2) past waypoints at -2.0 .. -0.5 s in BEV and their (4,) mask."""
    return relative_positions_bev(lidar2global, index, range(-HISTORY_STEPS, 0))


def mission_goal(future_bev: np.ndarray, future_mask: np.ndarray, threshold_m: float = 2.0) -> str:
    """The community rule: lateral offset of the last valid GT waypoint >= +2 m RIGHT, <= -2 m LEFT, else FORWARD.

    It derives from the future, as every published baseline's mission goal does.
    """
    valid = np.flatnonzero(np.asarray(future_mask).reshape(len(future_bev), -1)[:, 0] > 0)
    if len(valid) == 0:
        return "FORWARD"
    x = float(future_bev[valid[-1], 0])
    if x >= threshold_m:
        return "RIGHT"
    if x <= -threshold_m:
        return "LEFT"
    return "FORWARD"
