"""Expert meta-action labels (docs/data-format.md "Expert meta-action labels"): what a person (or the synthetic
scenario script) says the ego did in each 1-s interval after a keyframe, the reference the labelers are trained
on (``model``) and scored against.

One JSON object per line, one line per keyframe::

    {"sample_token": "…", "lateral": ["STRAIGHT", "VEER_LEFT", "TURN_LEFT"], "longitudinal": ["MAINTAIN", "DECELERATE", "DECELERATE"]}

``lateral[k]`` / ``longitudinal[k]`` label the interval [k, k+1] s, with the paper's label set (the action pool
of its prompt). Read strictly: bad JSON, a missing or unknown key, a label outside the set, not three labels, a
token given twice or (checked against a dataset) not one of its keyframes is one line naming the file and line.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from llavida_core.errors import UserError, brief_repr
from llavida_core.io import loads, write_jsonl

EXPERT_FILE = "expert_meta_actions.jsonl"  # beside the tables of a synthetic dataroot (ROOT/<version>/)
EXPERT_LATERAL = ("TURN_LEFT", "CHANGE_LANE_LEFT", "VEER_LEFT", "STRAIGHT", "VEER_RIGHT", "CHANGE_LANE_RIGHT",
                  "TURN_RIGHT")
EXPERT_LONGITUDINAL = ("BRAKE_TO_STOP", "DECELERATE", "MAINTAIN", "ACCELERATE")
KEYS = ("sample_token", "lateral", "longitudinal")
HEADS = (("lateral", EXPERT_LATERAL), ("longitudinal", EXPERT_LONGITUDINAL))
MAX_LINE_CHARS = 10_000  # a line of three labels is ~150 characters


@dataclass(frozen=True)
class ExpertLabels:
    lateral: tuple[str, str, str]
    longitudinal: tuple[str, str, str]

    def pairs(self) -> list[list[str]]:
        """``[[LAT, LON]] * 3``, the records' ``meta_actions`` layout."""
        return [[a, b] for a, b in zip(self.lateral, self.longitudinal)]


def _labels(row: dict, key: str, allowed: tuple[str, ...], where: str) -> tuple[str, str, str]:
    value = row[key]
    if not isinstance(value, list) or len(value) != 3:
        raise UserError(f"{where}: {key} is {brief_repr(value)}, not a list of 3 labels (one per 1-s interval)")
    for label in value:
        if label not in allowed:
            raise UserError(f"{where}: {key} label {brief_repr(label)} is not one of {', '.join(allowed)}")
    return tuple(value)


def parse_line(line: str, where: str) -> tuple[str, ExpertLabels]:
    """One line as ``(sample_token, labels)``; anything off is one UserError naming ``where`` (file:line)."""
    if len(line) > MAX_LINE_CHARS:
        raise UserError(f"{where}: line of {len(line)} characters, not one keyframe's labels")
    try:
        row = loads(line)
    except (ValueError, RecursionError) as err:
        raise UserError(f"{where}: not valid JSON ({str(err).splitlines()[0][:120]})") from None
    if not isinstance(row, dict):
        raise UserError(f"{where}: expected a JSON object {{sample_token, lateral, longitudinal}}, got "
                        f"{type(row).__name__}")
    missing = [k for k in KEYS if k not in row]
    extra = sorted(set(row) - set(KEYS))
    if missing or extra:
        raise UserError(f"{where}: {'missing key ' + repr(missing[0]) if missing else 'unknown key ' + repr(extra[0])}"
                        f" (a line holds exactly {', '.join(KEYS)})")
    token = row["sample_token"]
    if not isinstance(token, str) or not token or len(token) > 200:
        raise UserError(f"{where}: sample_token is {brief_repr(token)}, not a sample token")
    return token, ExpertLabels(_labels(row, "lateral", EXPERT_LATERAL, where),
                               _labels(row, "longitudinal", EXPERT_LONGITUDINAL, where))


def read_expert(path, known: set[str] | None = None, known_what: str = "the dataset") -> dict[str, ExpertLabels]:
    """Every keyframe's labels by sample token. ``known``: the tokens the file may name (a token outside it is
    refused, naming ``known_what``)."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"expert labels file not found: {path}")
    out: dict[str, ExpertLabels] = {}
    first_line: dict[str, int] = {}
    try:
        with open(path, encoding="utf-8") as f:
            for lineno, line in enumerate(f, 1):
                if not line.strip():
                    continue
                where = f"{path}:{lineno}"
                token, labels = parse_line(line, where)
                if token in out:
                    raise UserError(f"{where}: sample_token {token} is given twice (first at line {first_line[token]})")
                if known is not None and token not in known:
                    raise UserError(f"{where}: sample_token {token} is not a keyframe of {known_what}")
                out[token], first_line[token] = labels, lineno
    except UnicodeDecodeError:
        raise UserError(f"{path}: not UTF-8 text") from None
    if not out:
        raise UserError(f"{path}: no expert labels (one JSON object per line)")
    return out


def write_expert(path, rows) -> None:
    """``rows``: ``(sample_token, [3 lateral], [3 longitudinal])``, written atomically in the order given."""
    write_jsonl(path, ({"sample_token": t, "lateral": list(lat), "longitudinal": list(lon)} for t, lat, lon in rows))


def agreement(pred: list[list[str]], truth: list[list[str]]) -> dict:
    """Per head: overall % of intervals whose label equals the expert's, and per expert class (n, %). A ``None``
    prediction (an answer whose actions did not parse) counts as wrong."""
    out = {}
    for h, (head, classes) in enumerate(HEADS):
        p = np.array([None if row is None else row[h] for row in pred], dtype=object)
        t = np.array([row[h] for row in truth], dtype=object)
        per_class = {}
        for c in classes:
            sel = t == c
            if sel.any():
                per_class[c] = {"n": int(sel.sum()), "accuracy": round(100.0 * float((p[sel] == c).mean()), 2)}
        out[head] = {"n": int(len(t)), "accuracy": round(100.0 * float((p == t).mean()), 2) if len(t) else None,
                     "per_class": per_class}
    return out
