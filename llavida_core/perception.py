"""The perception-provider interface: key objects of a keyframe in the BEV frame (docs/metrics.md "The frame").

Providers: ``gt`` (annotations; training) and ``bevformer`` (detections; evaluation). Both feed the same
prompt. Selection of critical objects within L(v) = L0 + kappa * |v| is shared here.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

DEFAULT_L0_M = 20.0  # base radius (m); documented default, see docs/data-format.md
DEFAULT_KAPPA_S = 1.5  # radius growth per m/s of ego speed (s)


@dataclass
class ObjectState:
    """One object in the current keyframe's BEV frame (x right, y forward, metres; yaw 0 along +y, CCW)."""

    track_id: str
    category: str  # nuScenes category name, e.g. vehicle.car
    cls: str  # short class used in prompts: car, truck, bus, pedestrian, bicycle, motorcycle, ...
    position_bev: np.ndarray  # (2,)
    velocity_bev: np.ndarray  # (2,) absolute, m/s
    yaw_bev: float
    size_wlh: np.ndarray  # (3,)
    history_bev: np.ndarray  # (4, 2) at -2.0, -1.5, -1.0, -0.5 s
    history_mask: np.ndarray  # (4,)
    future_bev: np.ndarray | None = None  # (6, 2) at +0.5 ... +3.0 s (GT only)
    future_mask: np.ndarray | None = None  # (6,)
    score: float = 1.0


class PerceptionProvider(abc.ABC):
    name: ClassVar[str]
    provides_future: ClassVar[bool] = False

    @abc.abstractmethod
    def objects(self, context: Any, sample_token: str) -> list[ObjectState]:
        """All objects of one keyframe. ``context`` is the builder's scene context (devkit handle, frames)."""


def selection_radius(speed_mps: float, l0: float = DEFAULT_L0_M, kappa: float = DEFAULT_KAPPA_S) -> float:
    """L(v) = L0 + kappa * |v| (paper §3.3)."""
    return l0 + kappa * abs(speed_mps)


def select_key_objects(objects: list[ObjectState], speed_mps: float, *, l0: float = DEFAULT_L0_M,
                       kappa: float = DEFAULT_KAPPA_S, max_objects: int | None = None) -> list[ObjectState]:
    """Objects within L(v) of the ego, nearest first (ties by track id, so the order is deterministic)."""
    radius = selection_radius(speed_mps, l0, kappa)
    kept = [(float(np.hypot(*o.position_bev)), o.track_id, o) for o in objects]
    kept = sorted((k for k in kept if k[0] <= radius), key=lambda k: (k[0], k[1]))
    out = [o for _, _, o in kept]
    return out[:max_objects] if max_objects is not None else out
