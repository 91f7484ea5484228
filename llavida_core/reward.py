"""Rewards: score a sampled answer against its sample's GT (higher is better).

TPO ranks its K samples by a reward (y+ = the highest, y- = the lowest) and GRPO maximises one. A run's
reward is a weighted sum of plugins (``rewards: [{name: l2, weight: 1.0}, {name: collision, weight: 0.5}]``,
:class:`ComposedReward`); ``[]`` means ``tpo.reward`` alone with weight 1, the paper's ranking by d.
"""

from __future__ import annotations

import abc
import copy
import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from llavida_core.answer import ParsedAnswer
from llavida_core.plugin_options import NoOptions, validate_options


@dataclass
class Target:
    """What a reward may look at: the sample's GT trajectory and mask (6, 2), its record, and its GT
    occupancy (protocol -> packed stored maps (6, 200, 25), as ``gt/<split>.npz`` holds them; empty unless a
    reward ``needs_occupancy``)."""

    gt_traj: np.ndarray
    gt_mask: np.ndarray
    record: dict = field(default_factory=dict)
    occupancy: dict[str, np.ndarray] = field(default_factory=dict)
    map: object = None  # a SampleMap (llavida_core/evaluation/map_metrics.py) when a reward ``needs_map``


class Reward(abc.ABC):
    """A reward. Register a cheap, unconfigured instance; ``settings`` holds the parsed options of a configured
    one. A run gets it from ``Registry.reward(name, options)``: :meth:`parse_options`, then :meth:`configure`."""

    name: ClassVar[str]
    needs_occupancy: ClassVar[bool] = False
    needs_map: ClassVar[bool] = False  # the sample's map GT (boundary lines, drivable area) in ``Target.map``
    options: ClassVar[type[BaseModel]] = NoOptions  # extra="forbid"; listed by `llavida plugins list --json`
    settings: BaseModel | None = None

    @abc.abstractmethod
    def score(self, answer: ParsedAnswer, target: Target) -> float | None:
        """Reward of one answer (higher is better); ``None`` when it cannot be scored (e.g. no trajectory)."""

    def parse_options(self, options: dict | BaseModel | None) -> BaseModel:
        """A ``rewards`` term's ``options`` validated by :attr:`options`; a bad one is a one-line UserError
        naming the reward and the option."""
        return validate_options(self.options, options, f"rewards: {self.name}")

    def configure(self, settings: BaseModel) -> Reward:
        """A copy of this reward that scores with ``settings`` (the registered one stays as it is)."""
        bound = copy.copy(self)
        bound.settings = settings
        return bound


class L2Reward(Reward):
    """The paper's d_k (§3.4), negated: mean L2 of the waypoints at 1 s, 2 s and 3 s (indices 1, 3, 5)."""

    name = "l2"
    horizon_indices = (1, 3, 5)

    def mean_l2(self, parsed: ParsedAnswer, gt_traj) -> float | None:
        """d_k in metres (``ComposedReward.distance`` is the ranking of a whole reward, this is one answer's L2)."""
        if parsed.trajectory is None:
            return None
        idx = list(self.horizon_indices)
        err = np.asarray(parsed.trajectory, dtype=np.float64)[idx] - np.asarray(gt_traj, dtype=np.float64)[idx]
        return float(np.linalg.norm(err, axis=1).mean())

    def score(self, answer, target):
        d = self.mean_l2(answer, target.gt_traj)
        return None if d is None else -d


class CollisionOptions(BaseModel):
    """Options of the ``collision`` reward."""

    model_config = ConfigDict(extra="forbid")

    protocol: str = Field("uniad", description="the occupancy rule: uniad or stp3")

    @field_validator("protocol")
    @classmethod
    def _known(cls, protocol: str) -> str:
        from llavida_core.evaluation.metrics import PROTOCOLS

        if protocol not in PROTOCOLS:
            raise ValueError(f"must be one of {', '.join(PROTOCOLS)}, not {protocol!r}")
        return protocol


class CollisionReward(Reward):
    """Minus the share of the 6 planned steps whose ego box hits GT occupancy, by the evaluator's own test
    (``llavida_core.evaluation.metrics.per_sample``: steps where the GT box itself collides do not count).
    Option ``protocol``: ``uniad`` (default) or ``stp3``."""

    name = "collision"
    needs_occupancy = True
    options = CollisionOptions

    def __init__(self, protocol: str = "uniad"):
        self.protocol = protocol

    def configure(self, settings: CollisionOptions) -> CollisionReward:
        bound = super().configure(settings)
        bound.protocol = settings.protocol
        return bound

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
    """Σ weight · reward over the terms; ``None`` when any term cannot score the answer. ``plugins``: the plugin
    of each term (named when a term misbehaves)."""

    terms: list[tuple[Reward, float]]
    plugins: list[str | None] = field(default_factory=list)

    @property
    def needs_occupancy(self) -> bool:
        return any(r.needs_occupancy for r, _ in self.terms)

    @property
    def needs_map(self) -> bool:
        return any(r.needs_map for r, _ in self.terms)

    @property
    def names(self) -> list[str]:
        return [r.name for r, _ in self.terms]

    def score(self, answer: ParsedAnswer, target: Target) -> float | None:
        total = 0.0
        for i, (reward, weight) in enumerate(self.terms):
            s = self._term(i, reward, answer, target)
            if s is None:
                return None
            total += weight * s
        if not math.isfinite(total):
            from llavida_core.errors import UserError

            raise UserError(f"rewards: the weighted sum of {', '.join(self.names)} is {total} (not finite)")
        return total

    def _term(self, i: int, reward: Reward, answer: ParsedAnswer, target: Target) -> float | None:
        """One term's score: a finite float or None; anything else (NaN, a string, an exception) is a one-line
        error naming the reward and its plugin (a NaN used to read as "unscorable" and rank silently)."""
        from llavida_core.errors import PluginError, brief_repr, error_summary

        plugin = self.plugins[i] if i < len(self.plugins) else None
        where = f"reward {reward.name!r}" + (f" (plugin {plugin!r})" if plugin else "")
        try:
            value = reward.score(answer, target)
        except Exception as err:
            raise PluginError(f"{where}: score() raised {error_summary(err)}") from err
        if value is None:
            return None
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise PluginError(f"{where}: score() returned {brief_repr(value)} ({type(value).__name__}); a reward "
                              f"is a finite float or None")
        if not math.isfinite(float(value)):
            raise PluginError(f"{where}: score() returned {float(value)}; a reward is a finite float or None")
        return float(value)

    def distance(self, answer: ParsedAnswer, target: Target) -> float | None:
        """Minus the score: TPO's ranking (lower is better). With ``l2`` alone this is the paper's d."""
        s = self.score(answer, target)
        return None if s is None else -s


def compose(registry, terms, default: str = "l2") -> ComposedReward:
    """The run's reward from the config's ``rewards`` terms (``[]``: ``default`` alone, weight 1)."""
    chosen = [(default, 1.0, None)] if not terms else [(t.name, float(t.weight), dict(t.options)) for t in terms]
    return ComposedReward([(registry.reward(name, options), weight) for name, weight, options in chosen],
                          [registry.plugin_of("reward", name) for name, _, _ in chosen])
