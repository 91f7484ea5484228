"""The answer grammar (docs/metrics.md "Answers"): formatting, loss spans, and the one parser.

Canonical answer (paper appendix B)::

    <prediction> ... </prediction> <think> ... </think>

    ### Correct action: [['STRAIGHT', 'MAINTAIN'], ['STRAIGHT', 'MAINTAIN'], ['VEER_LEFT', 'DECELERATE']]

    ### 3-second trajectory: [(0.01, 4.52), ..., (0.30, 27.10)]

The direct-output form drops ``<prediction>`` and ``<think>``. The reward, ``evaluate`` and ``predict``
all parse through :func:`parse_answer`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

LATERAL = ("TURN_LEFT", "CHANGE_LANE_LEFT", "VEER_LEFT", "STRAIGHT", "VEER_RIGHT", "CHANGE_LANE_RIGHT",
           "TURN_RIGHT")
LONGITUDINAL = ("REVERSE", "BRAKE_TO_STOP", "DECELERATE", "MAINTAIN", "ACCELERATE")

ACTION_HEADER = "### Correct action:"
TRAJECTORY_HEADER = "### 3-second trajectory:"
DIRECT_TRIGGER = ACTION_HEADER  # a direct-output answer starts with this header
# Opt-in compact serialisation (never the default): one self-identifying line, actions as short codes,
# waypoints as centimetre deltas from the previous waypoint (cumulative sums of rounded cm are exact).
COMPACT_HEADER = "### traj-cm:"
LATERAL_CODES = {"TURN_LEFT": "TL", "CHANGE_LANE_LEFT": "CL", "VEER_LEFT": "VL", "STRAIGHT": "S",
                 "VEER_RIGHT": "VR", "CHANGE_LANE_RIGHT": "CR", "TURN_RIGHT": "TR"}
LONGITUDINAL_CODES = {"REVERSE": "R", "BRAKE_TO_STOP": "B", "DECELERATE": "D", "MAINTAIN": "M", "ACCELERATE": "A"}

# Span ids of answer tokens (docs/data-format.md "Loss spans"). Prompt and image tokens are SPAN_PROMPT.
SPAN_PROMPT, SPAN_OTHER, SPAN_REASONING, SPAN_META, SPAN_TRAJECTORY = 0, 1, 2, 3, 4
SPAN_NAMES = {SPAN_PROMPT: "prompt", SPAN_OTHER: "other", SPAN_REASONING: "reasoning", SPAN_META: "meta_action",
              SPAN_TRAJECTORY: "trajectory"}


def _num(v: float) -> str:
    s = f"{float(v):.2f}"
    return "0.00" if s == "-0.00" else s


def format_trajectory(trajectory) -> str:
    pts = np.asarray(trajectory, dtype=np.float64).reshape(-1, 2)
    return "[" + ", ".join(f"({_num(x)}, {_num(y)})" for x, y in pts) + "]"


def format_actions(actions) -> str:
    return "[" + ", ".join(f"['{lat}', '{lon}']" for lat, lon in actions) + "]"


def format_cm_steps(steps_cm) -> str:
    """``dx,dy;dx,dy;...`` of integer cm steps; dy has at least three digits (``0,045``), so the number after
    each comma has a near-constant length: a small model's early mistake is ending dy too soon."""
    out = []
    for dx, dy in np.asarray(steps_cm, dtype=np.int64).reshape(-1, 2):
        out.append(f"{int(dx)},{'-' if dy < 0 else ''}{abs(int(dy)):03d}")
    return ";".join(out)


def format_fixed_steps(steps_cm) -> str:
    """``+dx,+dy;...`` of integer cm steps with a sign and at least 3 digits each: every step has the same width, so a copy of a step sits a fixed number of tokens after its source (``answer_format: cm_fixed``)."""
    out = []
    for dx, dy in np.asarray(steps_cm, dtype=np.int64).reshape(-1, 2):
        out.append(f"{'-' if dx < 0 else '+'}{abs(int(dx)):03d},{'-' if dy < 0 else '+'}{abs(int(dy)):03d}")
    return ";".join(out)


def _cm_steps(trajectory) -> np.ndarray:
    cm = np.rint(np.asarray(trajectory, dtype=np.float64).reshape(-1, 2) * 100).astype(np.int64)
    return np.diff(np.vstack([[0, 0], cm]), axis=0)


def _codes(meta_actions) -> str:
    return ",".join(LATERAL_CODES[lat] + LONGITUDINAL_CODES[lon] for lat, lon in meta_actions)


def format_cm_fixed(trajectory, meta_actions) -> str:
    """``### traj-cm:+000,+483;...;SM,SM,VLD``: the six fixed-width steps first, the action codes last.

    Steps first put the answer's first step right after the prompt's last history step (``history_format:
    cm_fixed``), a fixed distance a small model learns to copy from. ``meta_actions`` None drops the codes.
    """
    # No space after the header: byte-level BPEs merge " -" into one token but not " +", which would move
    # the first step by a token whenever its sign changes.
    steps = format_fixed_steps(_cm_steps(trajectory))
    return f"{COMPACT_HEADER}{steps}" + ("" if meta_actions is None else f";{_codes(meta_actions)}")


def format_compact(trajectory, meta_actions) -> str:
    """``### traj-cm: SM,SM,VLD;-5,483;...``: ~34 LLaMA-3 / ~49 Qwen tokens instead of ~101 / ~116.

    ``meta_actions`` None (the meta-action ablation) writes the six steps alone: ``### traj-cm: -5,483;...``.
    """
    steps = format_cm_steps(_cm_steps(trajectory))
    if meta_actions is None:
        return f"{COMPACT_HEADER} {steps}"
    return f"{COMPACT_HEADER} {_codes(meta_actions)};{steps}"


def format_answer(trajectory, meta_actions, *, prediction: str | None = None, reasoning: str | None = None,
                  direct: bool = False, compact: bool | str = False) -> str:
    """``compact``: False (canonical), True or ``"compact"`` (codes then steps), ``"cm_fixed"`` (fixed-width
    steps then codes)."""
    if compact == "cm_fixed":
        tail = format_cm_fixed(trajectory, meta_actions)
    elif compact:
        tail = format_compact(trajectory, meta_actions)
    else:
        tail = f"{ACTION_HEADER} {format_actions(meta_actions)}\n\n{TRAJECTORY_HEADER} {format_trajectory(trajectory)}"
    if direct:
        return tail
    head = ""
    if prediction is not None:
        head += f"<prediction> {prediction} </prediction> "
    if reasoning is not None:
        head += f"<think> {reasoning} </think>"
    return f"{head.rstrip()}\n\n{tail}" if head else tail


# ---------------------------------------------------------------- spans
_REASON_RE = re.compile(r"<prediction>.*?</prediction>|<think>.*?</think>", re.DOTALL)


def answer_spans(text: str) -> list[tuple[int, int, int]]:
    """Character spans ``(start, end, span_id)`` of reasoning, meta-action and trajectory in an answer.

    Characters outside every span are SPAN_OTHER (headers, separators, end-of-turn text).
    """
    spans: list[tuple[int, int, int]] = [(m.start(), m.end(), SPAN_REASONING) for m in _REASON_RE.finditer(text)]
    for header, span_id, pattern in ((ACTION_HEADER, SPAN_META, re.compile(r"\s*(\[\s*\[.*?\]\s*\])", re.DOTALL)),
                                     (TRAJECTORY_HEADER, SPAN_TRAJECTORY, re.compile(r"\s*(\[[^\]]*\])", re.DOTALL))):
        at = text.find(header)
        if at < 0:
            continue
        m = pattern.match(text, at + len(header))
        if m:
            spans.append((m.start(1), m.end(1), span_id))
    at = text.find(COMPACT_HEADER)
    if at >= 0:
        m = re.compile(r"\s*(?:([A-Z,]+);)?([-+0-9,;]*?)(?:;([A-Z,]+))?(?![-+0-9,;A-Z])").match(
            text, at + len(COMPACT_HEADER))
        for group, span_id in ((1, SPAN_META), (2, SPAN_TRAJECTORY), (3, SPAN_META)):
            if m and m.group(group):
                spans.append((m.start(group), m.end(group), span_id))
    return sorted(spans)


def char_span_ids(text: str) -> np.ndarray:
    """Span id of every character of ``text``."""
    ids = np.full(len(text), SPAN_OTHER, dtype=np.int8)
    for start, end, span_id in answer_spans(text):
        ids[start:end] = span_id
    return ids


def token_span_ids(text: str, offsets) -> np.ndarray:
    """Span id per token from ``(start, end)`` character offsets into ``text``.

    A token belongs to the span of its first non-space character. An all-space token takes the span its
    first character lies in: the space inside ``(0.31, 8.92)`` (its own token for Qwen's pre-tokenizer) is
    trajectory, the one after a header is other.
    """
    chars = char_span_ids(text)
    out = np.full(len(offsets), SPAN_OTHER, dtype=np.int8)
    for i, (start, end) in enumerate(offsets):
        end = min(end, len(text))
        if start >= end:
            continue
        visible = next((c for c in range(start, end) if not text[c].isspace()), start)
        out[i] = chars[visible]
    return out


# ---------------------------------------------------------------- parsing
@dataclass
class ParsedAnswer:
    trajectory: np.ndarray | None  # (6, 2) float64, BEV frame
    meta_actions: list[tuple[str, str]] | None
    reason: str | None  # why the trajectory could not be parsed; None when it was
    format: str = "canonical"
    text: str | None = field(default=None, repr=False, compare=False)  # the answer as given (rewards may read it)

    @property
    def ok(self) -> bool:
        return self.trajectory is not None


_NUM = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"
_PAIR_RE = re.compile(rf"\(\s*({_NUM})\s*,\s*({_NUM})\s*\)")
_ACTION_PAIR_RE = re.compile(r"\[\s*['\"]([A-Z_]+)['\"]\s*,\s*['\"]([A-Z_]+)['\"]\s*\]")


def _parse_trajectory(text: str) -> tuple[np.ndarray | None, str | None]:
    at = text.find("3-second trajectory:")
    if at < 0:
        return None, "no '3-second trajectory:' header"
    rest = text[at + len("3-second trajectory:"):]
    m = re.match(r"\s*\[", rest)
    if not m:
        return None, "no '[' after the trajectory header"
    close = rest.find("]", m.end())
    if close < 0:
        return None, "trajectory list is not closed with ']'"
    body = rest[m.end():close]
    pairs = _PAIR_RE.findall(body)
    leftover = _PAIR_RE.sub("", body).replace(",", "").strip()
    if leftover:
        return None, f"unexpected text in the trajectory list: {leftover[:40]!r}"
    if len(pairs) != 6:
        return None, f"trajectory has {len(pairs)} waypoints, expected 6"
    try:
        traj = np.array([[float(x), float(y)] for x, y in pairs], dtype=np.float64)
    except (ValueError, OverflowError):
        return None, "trajectory holds a number that cannot be read"
    if not np.isfinite(traj).all():
        return None, "trajectory holds a non-finite number"
    return traj, None


def _parse_actions(text: str) -> list[tuple[str, str]] | None:
    at = text.find("Correct action:")
    if at < 0:
        return None
    rest = text[at + len("Correct action:"):]
    m = re.match(r"\s*\[(.*?\]\s*)\]", rest, re.DOTALL)
    if not m:
        return None
    pairs = _ACTION_PAIR_RE.findall(m.group(1))
    if len(pairs) != 3 or any(a not in LATERAL or b not in LONGITUDINAL for a, b in pairs):
        return None
    return [(a, b) for a, b in pairs]


_LAT_FROM_CODE = {v: k for k, v in LATERAL_CODES.items()}
_LON_FROM_CODE = {v: k for k, v in LONGITUDINAL_CODES.items()}
# three action codes (absent under the meta-action ablation), then six cm steps
_CODE = r"([A-Z]{1,2}[RBDMA])"
_COMPACT_RE = re.compile(r"\s*(?:([A-Z]{1,2}[RBDMA]),([A-Z]{1,2}[RBDMA]),([A-Z]{1,2}[RBDMA]);)?"
                         r"((?:-?\d{1,6},-?\d{1,6};){5}-?\d{1,6},-?\d{1,6})(?![\d,;])")


# answer_format cm_fixed: six signed fixed-width steps, then (unless ablated) the three codes
_CM_FIXED_RE = re.compile(r"\s*((?:[-+]\d{3,6},[-+]\d{3,6};){5}[-+]\d{3,6},[-+]\d{3,6})"
                          rf"(?:;{_CODE},{_CODE},{_CODE})?(?![\d,;A-Z])")


def _actions_from_codes(codes) -> list[tuple[str, str]] | None:
    if codes[0] is None:  # the codes are absent under the meta-action ablation
        return None
    pairs = [(_LAT_FROM_CODE.get(c[:-1]), _LON_FROM_CODE.get(c[-1])) for c in codes]
    return None if any(None in p for p in pairs) else pairs


def _trajectory_from_steps(steps: str) -> np.ndarray:
    deltas = np.array([[int(v) for v in pair.split(",")] for pair in steps.split(";")], dtype=np.int64)
    return np.cumsum(deltas, axis=0) / 100.0


def _parse_compact(text: str) -> ParsedAnswer:
    at = text.find(COMPACT_HEADER) + len(COMPACT_HEADER)
    m = _CM_FIXED_RE.match(text, at)
    if m:
        return ParsedAnswer(_trajectory_from_steps(m.group(1)), _actions_from_codes(m.groups()[1:]), None, "cm_fixed")
    m = _COMPACT_RE.match(text, at)
    if not m:
        return ParsedAnswer(None, None, "compact answer does not hold 3 action codes and 6 waypoints", "compact")
    return ParsedAnswer(_trajectory_from_steps(m.group(4)), _actions_from_codes(m.groups()[:3]), None, "compact")


def parse_answer(text: str) -> ParsedAnswer:
    """Parse an answer. Never raises; on failure ``trajectory`` is None and ``reason`` says why.

    The canonical form wins when present; the compact form is read only when its own header is there.
    """
    if not isinstance(text, str):
        return ParsedAnswer(None, None, f"answer is {type(text).__name__}, not text")
    if "3-second trajectory:" not in text and COMPACT_HEADER in text:
        parsed = _finite(_parse_compact(text))
    else:
        traj, reason = _parse_trajectory(text)
        parsed = _finite(ParsedAnswer(traj, _parse_actions(text), reason))
    parsed.text = text
    return parsed


MAX_COORD_M = 1e5  # beyond 100 km a waypoint is garbage; `1e999` parses as inf and made the metrics Infinity


def _finite(parsed: ParsedAnswer) -> ParsedAnswer:
    """An answer whose waypoints are not finite numbers within MAX_COORD_M is unparsed, with the reason."""
    t = parsed.trajectory
    if t is not None and not (np.isfinite(t).all() and np.abs(t).max() <= MAX_COORD_M):
        return ParsedAnswer(None, parsed.meta_actions, f"a waypoint is not finite or beyond {MAX_COORD_M:g} m",
                            parsed.format)
    return parsed
