"""The meta-action labeler interface (kind ``labeler``): the per-interval and cumulative meta-actions of a
keyframe from the ego kinematics of its 3 s window (paper appendix A.1 has two: rule-based and model-based).

A plugin registers a :class:`MetaActionLabeler` with ``register_labelers``; a build chooses one with
``data.options.labeler: {name, options}``. The registry parses ``options`` once with the labeler's pydantic
``options`` class (:meth:`MetaActionLabeler.parse_options`) and hands them to :meth:`~MetaActionLabeler.configure`,
whose result labels every keyframe of the build (:meth:`~MetaActionLabeler.label_many`, one call per scene).
The builder checks what a labeler returns (:func:`check_labels`), so a third party's labels cannot reach the
records malformed.
"""

from __future__ import annotations

import abc
import copy
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from pydantic import BaseModel, ValidationError

from llavida_core.answer import LATERAL, LONGITUDINAL
from llavida_core.errors import UserError, brief_repr
from llavida_core.plugin_options import NoOptions

WINDOW_KEYFRAMES = 7  # the current keyframe and the six after it (2 Hz, 3 s)
STEPS_PER_INTERVAL = 2  # keyframes per 1-s interval
N_INTERVALS = 3
DEFAULT_ACTION = ("STRAIGHT", "MAINTAIN")  # what a window without any pose after its start repeats first


@dataclass(frozen=True)
class EgoWindow:
    """What a labeler sees of one keyframe: the keyframe (index 0) and the six after it, from the ego poses
    (the speeds and yaw rates are the pose-based ones, whatever the CAN bus says). Only the first ``n_valid``
    entries exist (1..7); the others repeat the last one (the scene ended)."""

    yaw_global: np.ndarray  # (7,) rad, the nuScenes yaw of each ego pose, left positive
    speed: np.ndarray  # (7,) m/s
    pos_global: np.ndarray  # (7, 2) m, ego pose translation x, y
    yaw_rate: np.ndarray  # (7,) rad/s
    n_valid: int
    sample_token: str = ""

    def mask(self) -> list[int]:
        """1 for each interval whose end keyframe exists (the same for per-interval and cumulative labels)."""
        last = self.n_valid - 1
        return [1 if (k + 1) * STEPS_PER_INTERVAL <= last else 0 for k in range(N_INTERVALS)]


@dataclass
class MetaActions:
    """A labeler's answer for one keyframe: three ``[LAT, LON]`` per interval [k, k+1] s (the training
    labels), three over [0, k+1] s (reasoning verification) and the three interval masks."""

    per_interval: list
    cumulative: list
    mask: list


LATERAL_STRENGTH = {"STRAIGHT": 0, "VEER_LEFT": 1, "VEER_RIGHT": 1, "CHANGE_LANE_LEFT": 2, "CHANGE_LANE_RIGHT": 2,
                    "TURN_LEFT": 3, "TURN_RIGHT": 3}
LONGITUDINAL_STRENGTH = {"MAINTAIN": 0, "ACCELERATE": 1, "DECELERATE": 2, "REVERSE": 3, "BRAKE_TO_STOP": 4}


def cumulative_from_intervals(per_interval: list) -> list:
    """Cumulative labels [0, k+1] s composed from per-interval ones, for labelers that only label 1-s intervals:
    the strongest action of the intervals so far (lateral TURN > CHANGE_LANE > VEER > STRAIGHT; longitudinal
    BRAKE_TO_STOP > REVERSE > DECELERATE > ACCELERATE > MAINTAIN), the earliest among equals."""
    out = []
    for k in range(len(per_interval)):
        seen = per_interval[:k + 1]
        lat = max(seen, key=lambda p: LATERAL_STRENGTH[p[0]])[0]  # max keeps the first of equal keys
        lon = max(seen, key=lambda p: LONGITUDINAL_STRENGTH[p[1]])[1]
        out.append([lat, lon])
    return out


def fill_unobserved(per_interval: list, window: EgoWindow) -> list:
    """Intervals with no pose after their start repeat the interval before (``DEFAULT_ACTION`` for the first),
    as the rule-based labeler does."""
    out, prev = [], list(DEFAULT_ACTION)
    last = window.n_valid - 1
    for k, pair in enumerate(per_interval):
        if k * STEPS_PER_INTERVAL < last:
            prev = list(pair)
        out.append(list(prev))
    return out


class MetaActionLabeler(abc.ABC):
    """A meta-action labeler. Register a cheap, unconfigured instance (import torch or read files inside
    :meth:`configure` / :meth:`label`); ``settings`` holds the parsed options of a configured one."""

    name: ClassVar[str]
    options: ClassVar[type[BaseModel]] = NoOptions  # extra="forbid"; listed by `llavida plugins list --json`
    settings: BaseModel | None = None

    def parse_options(self, options: dict | BaseModel | None,
                      where: str = "data.options.labeler.options") -> BaseModel:
        """The options validated by :attr:`options`; a bad one is a one-line UserError naming it."""
        if isinstance(options, self.options):
            return options
        try:
            return self.options.model_validate(dict(options or {}))
        except ValidationError as err:
            first = err.errors()[0]
            key = ".".join(map(str, first["loc"]))
            what = "unknown option" if first["type"] == "extra_forbidden" else first["msg"]
            raise UserError(f"{where}{'.' + key if key else ''}: {what} (labeler {self.name!r})") from None

    def configure(self, settings: BaseModel) -> MetaActionLabeler:
        """A copy of this labeler that labels with ``settings``; override to check files before any work."""
        bound = copy.copy(self)
        bound.settings = settings
        return bound

    @abc.abstractmethod
    def label(self, window: EgoWindow) -> MetaActions:
        """The meta-actions of one keyframe."""

    def label_many(self, windows: list[EgoWindow]) -> list[MetaActions]:
        """The meta-actions of many keyframes (a scene's); override to batch."""
        return [self.label(w) for w in windows]

    def describe(self) -> dict:
        """What the dataset's metadata records of the labeler (and its fingerprint, when it is not the
        default): name and options, plus anything that changes the labels (a model's weight digest)."""
        settings = self.settings.model_dump(mode="json") if self.settings is not None else {}
        return {"name": self.name, "options": settings}


def _pairs(value, allowed: tuple[tuple[str, ...], tuple[str, ...]]) -> bool:
    return isinstance(value, (list, tuple)) and len(value) == N_INTERVALS and all(
        isinstance(p, (list, tuple)) and len(p) == 2 and p[0] in allowed[0] and p[1] in allowed[1] for p in value)


def check_labels(result, where: str) -> tuple[list, list, list]:
    """A labeler's result as plain lists ``(per_interval, cumulative, mask)``; anything malformed (another type,
    a label outside llavida's sets, not three intervals, a mask that is not 0/1) is one UserError line."""
    if not isinstance(result, MetaActions):
        raise UserError(f"{where}: the labeler returned {brief_repr(result)}, not MetaActions")
    sets = (LATERAL, LONGITUDINAL)
    for field in ("per_interval", "cumulative"):
        if not _pairs(getattr(result, field), sets):
            raise UserError(f"{where}: {field} is {brief_repr(getattr(result, field))}, not three [LATERAL, "
                            f"LONGITUDINAL] pairs of llavida's labels")
    mask = result.mask
    if not isinstance(mask, (list, tuple)) or len(mask) != N_INTERVALS or \
            any(isinstance(m, bool) or m not in (0, 1) for m in mask):
        raise UserError(f"{where}: mask is {brief_repr(mask)}, not three 0/1")
    return ([[str(a), str(b)] for a, b in result.per_interval], [[str(a), str(b)] for a, b in result.cumulative],
            [int(m) for m in mask])
