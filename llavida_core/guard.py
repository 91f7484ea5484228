"""What text and numbers from a dataset may hold before they reach a prompt or a gold answer.

One rule for every text source (table text, perception providers, annotator replies): no answer markup, since
a ``3-second trajectory: [...]`` inside a scene description became the gold trajectory (the parser reads the
first one). Numbers: finite, real (not text, not booleans), within physical bounds (docs/guarantees.md).
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from llavida_core.answer import MAX_COORD_M
from llavida_core.errors import UserError

# Answer headers (what parse_answer looks for, in any case and spacing), ``###`` headers, and tag-like tokens
# without spaces: <think>, </prediction>, a template's <image> or <|im_end|>.
ANSWER_MARKUP = re.compile(r"###|<\s*/?\s*[A-Za-z_|][^<>\s]*>|3\s*-\s*second\s+trajectory\s*:|correct\s+action\s*:"
                           r"|traj\s*-\s*cm\s*:", re.IGNORECASE)

# Physical bounds of the ego state (and of object velocities): beyond them a value is a broken record.
MAX_SPEED_MPS = 100.0  # 360 km/h
MAX_ACCEL_MPS2 = 100.0  # about 10 g
MAX_YAW_RATE_RADPS = 10.0  # more than 1.5 turns a second


def answer_markup(text: str) -> str | None:
    """The first piece of answer markup in ``text``, or None."""
    m = ANSWER_MARKUP.search(text)
    return m.group(0) if m else None


def check_text(value, where: str) -> str:
    """``value`` if it is text without answer markup; else a UserError naming ``where``."""
    if not isinstance(value, str):
        raise UserError(f"{where}: expected text, got {_shown(value)}")
    found = answer_markup(value)
    if found is not None:
        raise UserError(f"{where} holds answer markup {found!r} (it would become part of a prompt or a gold "
                        f"answer): {_shown(value)}")
    return value


def is_number(v) -> bool:
    """A finite int or float (a bool or a numeric string is not a number here)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _has_shape(value, shape: tuple) -> bool:
    if not shape:
        return is_number(value)
    return isinstance(value, (list, tuple)) and len(value) == shape[0] and all(_has_shape(v, shape[1:]) for v in value)


def check_numbers(value, shape: tuple, where: str, bound: float | None = None) -> np.ndarray:
    """``value`` (nested lists of ``shape``) as an array of finite numbers within ``bound``; else a UserError."""
    dims = "x".join(map(str, shape))
    if not _has_shape(value, shape):
        raise UserError(f"{where} is {_shown(value)}: expected {dims} finite numbers (non-finite or non-numeric "
                        f"values are refused)")
    arr = np.asarray(value, dtype=np.float64)
    if bound is not None and arr.size and np.abs(arr).max() > bound:
        raise UserError(f"{where} is {_shown(value)}: beyond the physical bound {bound:g}")
    return arr


def check_array(arr, where: str, bound: float) -> None:
    """Every value of a numeric array finite and within ``bound`` (for objects computed in memory)."""
    a = np.asarray(arr, dtype=np.float64)
    if not np.isfinite(a).all() or (a.size and np.abs(a).max() > bound):
        limit = f" or beyond {bound:g}" if math.isfinite(bound) else ""
        raise UserError(f"{where} is {_shown(a.tolist())}: not finite{limit}")


def is_inside(root: Path, name) -> bool:
    """Whether ``name`` is a non-empty path that stays inside ``root`` once joined and resolved (links too):
    ``../../tmp/secret`` and ``/etc/hostname`` do not."""
    if not isinstance(name, str) or not name:
        return False
    root = Path(root).resolve()
    return (root / name).resolve().is_relative_to(root)


def _shown(value) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


__all__ = ["ANSWER_MARKUP", "MAX_COORD_M", "MAX_ACCEL_MPS2", "MAX_SPEED_MPS", "MAX_YAW_RATE_RADPS", "answer_markup",
           "check_array", "check_numbers", "check_text", "is_inside", "is_int", "is_number"]
