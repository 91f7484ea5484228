"""The synthetic scenes' expert meta-action labels (``ROOT/<version>/expert_meta_actions.jsonl``): what the
scenario script *intended* in each 1-s interval after every keyframe, read off its manoeuvre phases (never off
the poses, which is the labelers' job).

Per interval [t, t + 1] s and axis, the phase covering most of it gives the label; time no phase of that axis
covers counts for ``STRAIGHT`` / ``MAINTAIN``, and a manoeuvre wins a tie with it (the earlier phase a tie
between phases). Phases: ``turn_*`` TURN_*, ``veer_*`` (a bend) VEER_*, ``lane_change_*`` CHANGE_LANE_* (the
whole change), ``accelerate`` ACCELERATE, ``decelerate`` and ``brake_to_stop`` DECELERATE, ``cruise`` and
``stand_still`` MAINTAIN; an interval in which a ``brake_to_stop`` phase ends (t < stop <= t + 1) is
BRAKE_TO_STOP. Intervals past the scene's end get the same rule (no phase: STRAIGHT / MAINTAIN); the dataset
masks them. Pure arithmetic: it draws no random number, so no other file of the set changes.
"""

from __future__ import annotations

from llavida_core.data.synth.scenario import KEYFRAME_DT, N_KEYFRAMES, Phase

LATERAL_OF = {"turn_left": "TURN_LEFT", "turn_right": "TURN_RIGHT", "veer_left": "VEER_LEFT",
              "veer_right": "VEER_RIGHT", "lane_change_left": "CHANGE_LANE_LEFT",
              "lane_change_right": "CHANGE_LANE_RIGHT"}
LONGITUDINAL_OF = {"accelerate": "ACCELERATE", "decelerate": "DECELERATE", "brake_to_stop": "DECELERATE",
                   "cruise": "MAINTAIN", "stand_still": "MAINTAIN"}
DEFAULT = {"lateral": "STRAIGHT", "longitudinal": "MAINTAIN"}
EPS = 1e-9


def _overlap(p: Phase, a: float, b: float) -> float:
    return max(0.0, min(p.t_end, b) - max(p.t_start, a))


def interval_label(phases: list[Phase], axis: str, a: float, b: float) -> str:
    """The intended label of one axis over [a, b] (seconds after the first keyframe)."""
    names = LATERAL_OF if axis == "lateral" else LONGITUDINAL_OF
    mine = [p for p in phases if p.manoeuvre in names]
    if axis == "longitudinal" and any(p.manoeuvre == "brake_to_stop" and a + EPS < p.t_end <= b + EPS for p in mine):
        return "BRAKE_TO_STOP"
    covered = [_overlap(p, a, b) for p in mine]
    if not covered or max(covered) <= 0.0:
        return DEFAULT[axis]
    best = covered.index(max(covered))  # the first of equals
    uncovered = max(0.0, (b - a) - sum(covered))
    return names[mine[best].manoeuvre] if covered[best] + EPS >= uncovered else DEFAULT[axis]


def keyframe_labels(phases: list[Phase], k: int) -> tuple[list[str], list[str]]:
    """(3 lateral, 3 longitudinal) labels of the intervals after keyframe ``k``."""
    t = k * KEYFRAME_DT
    spans = [(t + j, t + j + 1.0) for j in range(3)]
    return ([interval_label(phases, "lateral", a, b) for a, b in spans],
            [interval_label(phases, "longitudinal", a, b) for a, b in spans])


def scene_rows(phases: list[Phase], tokens: list[str]) -> list[tuple[str, list[str], list[str]]]:
    """``(sample_token, lateral, longitudinal)`` of every keyframe of a scene."""
    assert len(tokens) == N_KEYFRAMES
    return [(tok, *keyframe_labels(phases, k)) for k, tok in enumerate(tokens)]
