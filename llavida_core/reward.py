"""Rewards: score a sampled answer against its sample's GT (higher is better).

TPO ranks its K samples by a reward (y+ = the highest, y- = the lowest) and GRPO maximises one. A run's
reward is a weighted sum of plugins (``rewards: [{name: l2, weight: 1.0}, {name: collision, weight: 0.5}]``,
:class:`ComposedReward`); ``[]`` means ``tpo.reward`` alone with weight 1, the paper's ranking by d.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from llavida_core.answer import ParsedAnswer


@dataclass
class Target:
    """What a reward may look at: the sample's GT trajectory and mask (6, 2), its record, and its GT
    occupancy (protocol -> packed stored maps (6, 200, 25), as ``gt/<split>.npz`` holds them; empty unless a
    reward ``needs_occupancy``)."""

    gt_traj: np.ndarray
    gt_mask: np.ndarray
    record: dict = field(default_factory=dict)
    occupancy: dict[str, np.ndarray] = field(default_factory=dict)


class Reward(abc.ABC):
    name: ClassVar[str]
    needs_occupancy: ClassVar[bool] = False

    @abc.abstractmethod
    def score(self, answer: ParsedAnswer, target: Target) -> float | None:
        """Reward of one answer (higher is better); ``None`` when it cannot be scored (e.g. no trajectory)."""

    def configure(self, options: dict) -> Reward:
        """This reward with ``options`` (a ``rewards`` term's ``options``); none are accepted by default."""
        if options:
            from llavida_core.errors import UserError

            raise UserError(f"rewards: {self.name} takes no options, got {', '.join(sorted(options))}")
        return self


class L2Reward(Reward):
    """The paper's d_k (§3.4), negated: mean L2 of the waypoints at 1 s, 2 s and 3 s (indices 1, 3, 5)."""

    name = "l2"
    horizon_indices = (1, 3, 5)

    def distance(self, parsed: ParsedAnswer, gt_traj) -> float | None:
        if parsed.trajectory is None:
            return None
        idx = list(self.horizon_indices)
        err = np.asarray(parsed.trajectory, dtype=np.float64)[idx] - np.asarray(gt_traj, dtype=np.float64)[idx]
        return float(np.linalg.norm(err, axis=1).mean())

    def score(self, answer, target):
        d = self.distance(answer, target.gt_traj)
        return None if d is None else -d


class CollisionReward(Reward):
    """Minus the share of the 6 planned steps whose ego box hits GT occupancy, by the evaluator's own test
    (``llavida_core.evaluation.metrics.per_sample``: steps where the GT box itself collides do not count).
    Option ``protocol``: ``uniad`` (default) or ``stp3``."""

    name = "collision"
    needs_occupancy = True

    def __init__(self, protocol: str = "uniad"):
        self.protocol = protocol

    def configure(self, options):
        from llavida_core.errors import UserError
        from llavida_core.evaluation.metrics import PROTOCOLS

        bad = sorted(set(options) - {"protocol"})
        if bad:
            raise UserError(f"rewards: collision has no option {bad[0]!r} (known: protocol)")
        protocol = options.get("protocol", self.protocol)
        if protocol not in PROTOCOLS:
            raise UserError(f"rewards: collision protocol must be one of {', '.join(PROTOCOLS)}, not {protocol!r}")
        return CollisionReward(protocol)

    def score(self, answer, target):
        from llavida_core.evaluation.metrics import per_sample

        if answer.trajectory is None:
            return None
        packed = target.occupancy.get(self.protocol)
        if packed is None:
            raise ValueError(f"collision reward: no {self.protocol} occupancy for this sample")
        values = per_sample(np.asarray(answer.trajectory, dtype=np.float64)[None], np.asarray(target.gt_traj)[None],
                            np.asarray(target.gt_mask)[None], np.asarray(packed)[None], self.protocol)
        return -float(values["box"].mean())


class FormatReward(Reward):
    """1 when the answer parses to a trajectory, else 0 (never ``None``)."""

    name = "format"

    def score(self, answer, target):
        return 1.0 if answer.trajectory is not None else 0.0


@dataclass
class ComposedReward:
    """Σ weight · reward over the terms; ``None`` when any term cannot score the answer."""

    terms: list[tuple[Reward, float]]

    @property
    def needs_occupancy(self) -> bool:
        return any(r.needs_occupancy for r, _ in self.terms)

    @property
    def names(self) -> list[str]:
        return [r.name for r, _ in self.terms]

    def score(self, answer: ParsedAnswer, target: Target) -> float | None:
        total = 0.0
        for reward, weight in self.terms:
            s = reward.score(answer, target)
            if s is None or not np.isfinite(s):
                return None
            total += weight * float(s)
        return total

    def distance(self, answer: ParsedAnswer, target: Target) -> float | None:
        """Minus the score: TPO's ranking (lower is better). With ``l2`` alone this is the paper's d."""
        s = self.score(answer, target)
        return None if s is None else -s


def compose(registry, terms, default: str = "l2") -> ComposedReward:
    """The run's reward from the config's ``rewards`` terms (``[]``: ``default`` alone, weight 1)."""
    if not terms:
        return ComposedReward([(registry.reward(default), 1.0)])
    return ComposedReward([(registry.reward(t.name).configure(dict(t.options)), float(t.weight)) for t in terms])
