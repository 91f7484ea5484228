"""Prediction files: the formats ``llavida evaluate`` reads, and the one shape rule applied to them.

- JSON object ``{token: [[x, y]] * 6}`` (a string value is read as a raw answer);
- JSONL of ``{"token", "trajectory"}`` or of raw answers ``{"token", "text"}``;
- a pickle of ``{token: array}`` (Agent-Driver's ``pred_trajs_dict.pkl``), read only through
  :mod:`llavida_core.evaluation.safe_pickle`.

:func:`load_predictions` keeps the values as they are (arrays, lists or :class:`ParsedAnswer`); shapes are
checked by :func:`coerce_prediction`, only for tokens the GT has, as the reference does.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from llavida_core.answer import MAX_COORD_M, ParsedAnswer, parse_answer
from llavida_core.errors import UserError
from llavida_core.evaluation.groundtruth import load_gt  # noqa: F401  (re-exported: one place to import from)
from llavida_core.evaluation.safe_pickle import safe_load
from llavida_core.io import iter_jsonl, iter_object

ACCEPTED_SHAPES = ((6, 2), (12,), (1, 6, 2))


class Predictions(dict):
    """token -> prediction, and the number of entries for tokens outside the GT that were dropped unread
    (when :func:`load_predictions` was given the GT's tokens)."""

    extra_tokens: int = 0


def _from_rows(rows, path: Path, keep=None) -> Predictions:
    out = Predictions()
    for lineno, row in enumerate(rows, 1):
        if not isinstance(row, dict):
            raise UserError(f"{path}: row {lineno} is not a JSON object")
        token = row.get("token", row.get("sample_token"))
        if not isinstance(token, str):
            raise UserError(f"{path}: row {lineno} has no string field 'token'")
        if keep is not None and token not in keep:
            out.extra_tokens += 1
            continue
        if token in out:
            raise UserError(f"{path}: token {token} appears twice (row {lineno})")
        if "trajectory" in row:
            out[token] = row["trajectory"]
        elif "text" in row:
            out[token] = parse_answer(row["text"])
        else:
            raise UserError(f"{path}: row {lineno} (token {token}) has neither 'trajectory' nor 'text'")
    return out


ROW_KEYS = ("token", "sample_token", "trajectory", "text")  # the keys of a one-line JSONL row


def _add(out: Predictions, key: str, value, keep, path: Path) -> None:
    if keep is not None and key not in keep:
        out.extra_tokens += 1
    elif key in out:
        raise UserError(f"{path}: not valid JSON (key {key!r} appears twice in one object)")
    else:
        out[key] = parse_answer(value) if isinstance(value, str) else value


def _from_object(text: str, path: Path, keep) -> Predictions | None:
    """A JSON object of token -> prediction, read one value at a time and kept only for ``keep``'s tokens;
    None when the text is not JSON and the file may be JSONL."""
    out, aside = Predictions(), {}
    items = iter_object(text, str(path))
    while True:
        try:
            key, value = next(items)
        except StopIteration:
            break
        except UserError:
            if path.suffix == ".json":
                raise
            return None
        if key is None:
            raise UserError(f"{path}: expected a JSON object of sample token -> [[x, y] x 6]")
        if key in ROW_KEYS:
            aside[key] = value
        else:
            _add(out, key, value, keep, path)
    if "token" in aside and ("trajectory" in aside or "text" in aside):
        return _from_rows([aside], path, keep)  # a one-line JSONL file
    for key, value in aside.items():
        _add(out, key, value, keep, path)
    return out


def load_predictions(path, tokens=None) -> Predictions:
    """Read a predictions file into ``{token: array-like | ParsedAnswer}``; the format is detected.

    ``tokens`` (the GT's): entries for other tokens are counted (``extra_tokens``) but neither parsed nor
    kept, so a file with 10**6 of them costs seconds and holds no more than the GT's (it took 1.4 GB)."""
    path = Path(path)
    keep = set(tokens) if tokens is not None else None
    if not path.is_file():
        raise UserError(f"predictions file not found: {path}")
    with open(path, "rb") as f:
        head = f.read(1)
    if path.suffix in (".pkl", ".pickle") or head == b"\x80":
        obj = safe_load(path, what="predictions file")
        if not isinstance(obj, dict) or not all(isinstance(k, str) for k in obj):
            raise UserError(f"{path}: expected a pickled dict of sample token -> (6, 2) array")
        out = Predictions((k, v) for k, v in obj.items() if keep is None or k in keep)
        out.extra_tokens = len(obj) - len(out)
        return out
    if path.suffix != ".jsonl":
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            raise UserError(f"{path}: not UTF-8 text") from None
        out = _from_object(text, path, keep)
        if out is not None:
            return out
    return _from_rows(iter_jsonl(path, "predictions file"), path, keep)


def coerce_prediction(token: str, value) -> tuple[np.ndarray | None, list | None, str | None]:
    """``(trajectory (6, 2) float64 | None, meta_actions | None, reason | None)`` for one prediction.

    A text answer that does not parse gives ``(None, None, reason)``; an array of a shape other than
    (6, 2), (12,) or (1, 6, 2), or with non-finite numbers, is a UserError naming the token.
    """
    if isinstance(value, ParsedAnswer):
        return value.trajectory, value.meta_actions, value.reason
    if not _numeric(value):  # np.asarray would read "1.5" and True as numbers
        raise UserError(f"prediction for token {token} is not a numeric (6, 2) array (strings, booleans or "
                        f"another shape)")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (ValueError, TypeError):
        raise UserError(f"prediction for token {token} is not a numeric array") from None
    if arr.shape not in ACCEPTED_SHAPES:
        raise UserError(f"prediction for token {token} has shape {arr.shape}; expected (6, 2), (12,) or "
                        f"(1, 6, 2)")
    if not np.isfinite(arr).all():
        raise UserError(f"prediction for token {token} holds a non-finite number")
    if np.abs(arr).max() > MAX_COORD_M:
        raise UserError(f"prediction for token {token} has a coordinate beyond {MAX_COORD_M:g} m")
    return arr.reshape(6, 2), None, None


def _numeric(value, depth: int = 0) -> bool:
    """Numbers all the way down: lists/tuples of int/float (not bool), or a numeric numpy array. At most 3
    levels of at most 12 items (every accepted shape fits), so a shared-reference bomb is not walked."""
    if isinstance(value, np.ndarray):
        return value.dtype.kind in "iuf" and value.size <= 12
    if isinstance(value, (list, tuple)):
        return depth < 3 and len(value) <= 12 and all(_numeric(v, depth + 1) for v in value)
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
