"""The reward interface: scores a sampled answer for TPO ranking (lower distance = better)."""

from __future__ import annotations

import abc
from typing import ClassVar

import numpy as np

from llavida_core.answer import ParsedAnswer


class Reward(abc.ABC):
    name: ClassVar[str]

    @abc.abstractmethod
    def distance(self, parsed: ParsedAnswer, gt_traj: np.ndarray, gt_mask: np.ndarray, record: dict) -> float | None:
        """Distance of an answer to the GT (lower is better); ``None`` when unusable (ranks worst)."""


class L2Reward(Reward):
    """The paper's d_k (§3.4): mean L2 of the waypoints at 1 s, 2 s and 3 s (indices 1, 3, 5)."""

    name = "l2"
    horizon_indices = (1, 3, 5)

    def distance(self, parsed, gt_traj, gt_mask, record):
        if parsed.trajectory is None:
            return None
        idx = list(self.horizon_indices)
        err = np.asarray(parsed.trajectory, dtype=np.float64)[idx] - np.asarray(gt_traj, dtype=np.float64)[idx]
        return float(np.linalg.norm(err, axis=1).mean())
