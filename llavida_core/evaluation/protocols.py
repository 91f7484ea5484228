"""The two open-loop protocols as data (docs/metrics.md "Frames and protocols"): what ST-P3's and UniAD's
reference evaluators do differently, in one table read by ``metrics``, ``reference`` and ``per_sample``
instead of string tests in each (nuscenes-devkit's one config per evaluation task is the model)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence


@dataclass(frozen=True)
class Protocol:
    name: str
    negate_x: bool  # ST-P3 negates the trajectory's x once before its collision tests
    flip_maps: bool  # ST-P3's maps are stored image-like; its evaluator flips both axes before testing
    cumulative: bool  # ST-P3's value at a horizon averages steps 0..horizon; UniAD reads the step itself

    def horizon(self, per_step: Sequence[float], k: int) -> float:
        """The protocol's value at step ``k`` (1 s = 1, 2 s = 3, 3 s = 5) from per-step means."""
        return sum(per_step[: k + 1]) / (k + 1) if self.cumulative else per_step[k]


STP3 = Protocol("stp3", negate_x=True, flip_maps=True, cumulative=True)
UNIAD = Protocol("uniad", negate_x=False, flip_maps=False, cumulative=False)
BY_NAME = {p.name: p for p in (STP3, UNIAD)}


def get(name: str) -> Protocol:
    try:
        return BY_NAME[name]
    except KeyError:
        raise ValueError(f"unknown protocol {name!r}; known: {', '.join(BY_NAME)}") from None
