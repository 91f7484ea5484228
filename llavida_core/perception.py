"""The perception-provider interface: key objects of a keyframe in the BEV frame (docs/metrics.md "The frame").

Providers: ``gt`` (annotations; training) and ``bevformer`` (detections; evaluation). Both feed the same
prompt. Selection of critical objects within L(v) = L0 + kappa * |v| is shared here.
"""

from __future__ import annotations

import abc
import copy
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from pydantic import BaseModel

from llavida_core.errors import UserError
from llavida_core.guard import MAX_COORD_M, MAX_SPEED_MPS, check_array, check_text
from llavida_core.plugin_options import NoOptions, validate_options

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
    """A perception provider. Register a cheap, unconfigured instance (read files inside :meth:`objects`);
    ``settings`` holds the parsed options of a configured one. A build gets it from
    ``Registry.perception(name, options, source)``: :meth:`with_source` for ``NAME:SOURCE``, then
    :meth:`parse_options` and :meth:`configure`."""

    name: ClassVar[str]
    provides_future: ClassVar[bool] = False
    options: ClassVar[type[BaseModel]] = NoOptions  # extra="forbid"; listed by `llavida plugins list --json`
    settings: BaseModel | None = None

    def parse_options(self, options: dict | BaseModel | None) -> BaseModel:
        """``options`` (``perception_options``) validated by :attr:`options` on top of this provider's settings
        (those :meth:`with_source` gave); a bad one is a one-line UserError naming the provider and the option."""
        return validate_options(self.options, options, f"perception {self.name}:", self.settings)

    def configure(self, settings: BaseModel) -> PerceptionProvider:
        """A copy of this provider with ``settings``; override it when the provider holds state (caches) that a
        copy must not share."""
        bound = copy.copy(self)
        bound.settings = settings
        return bound

    def with_source(self, source: str) -> PerceptionProvider:
        """This provider reading ``source`` (``--perception NAME:SOURCE``, e.g. a detections file), configured;
        a provider that takes one overrides this."""
        raise UserError(f"perception provider {self.name!r} takes no source (got {f'{self.name}:{source}'!r})")

    @property
    def source(self) -> str | None:
        """What dataset metadata records as the perception (None: the name it was chosen by)."""
        return None

    def describe(self) -> dict | None:
        """Provenance for dataset metadata (a file and its digest, the options), or None."""
        return None

    @abc.abstractmethod
    def objects(self, context: Any, sample_token: str) -> list[ObjectState]:
        """All objects of one keyframe. ``context`` is the builder's scene context (devkit handle, frames)."""


MAX_SIZE_M = 1000.0  # as the table reader's bound on annotation sizes


# The form of an ObjectState's arrays (None allowed for the future of a detector's objects).
OBJECT_SHAPES = {"position_bev": (2,), "velocity_bev": (2,), "size_wlh": (3,), "history_bev": (4, 2),
                 "history_mask": (4,), "future_bev": (6, 2), "future_mask": (6,)}


def _malformed(o) -> str | None:
    """What is wrong with the form of one provider object (its type, field types, array shapes), or None."""
    from llavida_core.errors import brief_repr

    if not isinstance(o, ObjectState):
        return f"is {brief_repr(o)}, not an ObjectState"
    for name in ("track_id", "category", "cls"):
        if not isinstance(getattr(o, name), str) or not getattr(o, name):
            return f"its {name} is {brief_repr(getattr(o, name))}, not text"
    for name, shape in OBJECT_SHAPES.items():
        value = getattr(o, name)
        if value is None and name.startswith("future_"):
            continue
        try:
            kind = np.asarray(value).dtype.kind if isinstance(value, (np.ndarray, list, tuple)) else None
        except ValueError:  # ragged nesting
            kind = None
        if kind not in ("i", "u", "f") or np.shape(value) != shape:
            return f"its {name} is {brief_repr(value)}, not {'x'.join(map(str, shape))} numbers"
    for name in ("yaw_bev", "score"):
        value = getattr(o, name)
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
            return f"its {name} is {brief_repr(value)}, not a number"
    return None


def check_objects(objects: list[ObjectState], where: str) -> list[ObjectState]:
    """A provider's objects as the prompt and the answer need them (any provider, built-in or not): a list of
    ObjectState with arrays of the documented shapes (else a PluginError naming the object), class and
    category text without answer markup, finite numbers within bounds (positions 100 km, speeds 100 m/s)."""
    from llavida_core.errors import PluginError, brief_repr

    if not isinstance(objects, (list, tuple)):
        raise PluginError(f"{where}: objects() returned {brief_repr(objects)}, not a list of ObjectState")
    for i, o in enumerate(objects):
        problem = _malformed(o)
        if problem is not None:
            raise PluginError(f"{where}: objects() returned a malformed object: object {i} {problem}")
    for o in objects:
        at = f"{where} object {o.track_id!r}"
        check_text(o.cls, f"{at} cls")
        check_text(o.category, f"{at} category")
        for name, bound in (("position_bev", MAX_COORD_M), ("velocity_bev", MAX_SPEED_MPS), ("yaw_bev", np.inf),
                            ("size_wlh", MAX_SIZE_M), ("history_bev", MAX_COORD_M), ("future_bev", MAX_COORD_M),
                            ("score", np.inf)):
            value = getattr(o, name)
            if value is not None or name != "future_bev":
                check_array(value, f"{at} {name}", bound)
    return objects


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
