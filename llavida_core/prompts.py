"""The human / assistant messages of the paper's appendix B, rendered from a dataset record.

Options (recorded in DS/metadata.json and checked at training / prediction):

* ``layout``: ``paper`` (images, then the appendix's one human string) or ``schema_first`` (every constant
  part — camera sentence, task, action pool, coordinate instruction — first and byte-identical across samples,
  then the images, then the per-sample ego / perception text), so a prefix KV cache covers the constant part;
  or ``system`` (the same constant text as a system turn, then a user turn with the images and the per-sample
  text: templates that render a turn's images before its text, like LLaVA-NeXT's, keep the constant part
  ahead of the first image only this way).
* ``views``: ``all`` (six cameras in the paper's order rear, rear-left, rear-right, front, front-left,
  front-right) or ``front`` (CAM_FRONT only; the camera sentence changes with it).
* ``variant``: ``default`` states our sign convention (x positive to the right) in the coordinate
  instruction; ``paper_verbatim`` is the appendix text word for word.
* ``answer_format``: ``canonical`` (appendix B) or the opt-in ``compact`` line (``### traj-cm: ...``).
* ``history_format``: ``waypoints`` (the paper's 2 s history as BEV waypoints in metres) or the opt-in
  ``cm_steps`` (the same history as centimetre steps per 0.5 s, oldest first, written like the compact
  answer's steps, so constant velocity is "repeat the last step"; pairs with ``answer_format: compact``).
* ``answer_format: cm_fixed`` / ``history_format: cm_fixed`` (opt-in, used together): the steps written with
  a sign and a fixed width (``+000,+453``), the answer's steps before its action codes, and the ego state
  written last in the user turn (after the objects), ending with its history and its velocity as one such
  step (``velocity in cm per 0.5 s:+000,+453``): the answer's first step then sits a fixed number of tokens
  after it, and constant velocity is a copy at a fixed distance, which a small model learns far sooner than
  a copy from a varying position (there is no space before a sign, since BPEs merge " -" but not " +").
* ``instruction``: ``paper`` (appendix B's task, action pool and coordinate text) or the opt-in ``brief`` (a
  one-sentence task naming the answer's own grammar and the sign convention: 75 instead of 365 constant
  tokens with the tiny Qwen tokenizer, which were most of a front-view prompt).
* ``ablations``: input side ``ego`` / ``objects``; label side ``motion`` (the ``<prediction>`` object
  forecasts), ``reasoning`` (``<think>``), ``meta_action`` (the action list). Each removes its part from both
  the instruction and the answer. ``object_history`` adds each object's 2 s history to the perception string.

The assistant answer is written by :func:`llavida_core.answer.format_answer` (the one formatter).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict

from llavida_core.answer import (
    ACTION_HEADER,
    format_actions,
    format_answer,
    format_cm_steps,
    format_fixed_steps,
    format_trajectory,
)

CAMERA_ORDER = ("CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT", "CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT")
MISSION_TEXT = {"LEFT": "turn left", "RIGHT": "turn right", "FORWARD": "go straight"}


# Opt-in forms (never the defaults); BuildOptions uses the same types.
AnswerFormat = Literal["canonical", "compact", "cm_fixed"]
HistoryFormat = Literal["waypoints", "cm_steps", "cm_fixed"]


class Ablations(BaseModel):
    model_config = ConfigDict(extra="forbid")

    ego: bool = True
    objects: bool = True
    motion: bool = True
    reasoning: bool = True
    meta_action: bool = True


class PromptOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")

    layout: Literal["paper", "schema_first", "system"] = "paper"
    views: Literal["all", "front"] = "all"
    variant: Literal["default", "paper_verbatim"] = "default"
    ablations: Ablations = Ablations()
    object_history: bool = False
    # "compact" is the opt-in one-line answer (answer.format_compact: ~49 instead of ~116 Qwen tokens for the
    # action list + trajectory); never the default. It carries the action codes unless meta_action is ablated.
    answer_format: AnswerFormat = "canonical"
    # "cm_steps" is the opt-in history written as the compact answer's cm steps; never the default.
    history_format: HistoryFormat = "waypoints"
    # "brief" is the opt-in short task text that names the answer's own grammar; never the default.
    instruction: Literal["paper", "brief"] = "paper"


# ---------------------------------------------------------------- constant text (appendix B)
CAMERA_SENTENCE = {
    "all": ("You are provided with six synchronized camera images captured from the ego-vehicle "
            "in the following order: rear, rear-left, rear-right, front, front-left, and front-right. "),
    "front": "You are provided with one camera image captured from the ego-vehicle's front camera. ",
}
TASK_MOTION = (
    "First, formulate a concise context that integrates scene perception and short-term motion prediction. "
    "You should provide approximate 2-D Bird-Eye-View coordinates for every notable object's future waypoints in 3 seconds "
    "in your reasoning process. The higher the ego velocity is, the more distant objects you should consider. ")
TASK_REASONING = (
    "Then, based on perception and prediction, provide your chain-of-thought reasoning about the current driving scene, "
    "integrating potential effects of the notable objects, road and contextual factors, semantic grounding, "
    "and the driver's mental picture. ")
TASK_META = (
    "After that, derive an appropriate driving decision sequence for 3 seconds ahead (one decision per second) and return it exactly "
    "as a list of lists in the format [['<LATERAL>', '<LONGITUDINAL>'], ['<LATERAL>', '<LONGITUDINAL>'], ['<LATERAL>', '<LONGITUDINAL>']]. ")
TASK_TRAJECTORY = (
    "Finally, based on all context and the derived driving decisions, plan a safe, feasible 3-second trajectory of 6 waypoints and return it exactly "
    "as a list of waypoint tuples in the format [(x1,y1), (x2,y2), (x3,y3), (x4,y4), (x5,y5), (x6,y6)] "
    "(one waypoint per 0.5 s). ")
ACTION_POOL = (
    "<meta action pool> Permissible lateral actions: VEER_LEFT | VEER_RIGHT | CHANGE_LANE_LEFT | CHANGE_LANE_RIGHT | STRAIGHT | TURN_LEFT | TURN_RIGHT. "
    "Permissible longitudinal actions: ACCELERATE | MAINTAIN | DECELERATE | BRAKE_TO_STOP. </meta action pool> ")
COORDINATES = {
    "paper_verbatim": ("<coordinate instruction> Coordinates: X-axis is lateral (left/right), Y-axis is longitudinal (forward). "
                       "You are at (0,0). Units: meters. </coordinate instruction>"),
    "default": ("<coordinate instruction> Coordinates: X-axis is lateral (positive to the right, negative to the left), "
                "Y-axis is longitudinal (positive forward). You are at (0,0). Units: meters. </coordinate instruction>"),
}


def views_for(options: PromptOptions) -> tuple[str, ...]:
    return CAMERA_ORDER if options.views == "all" else ("CAM_FRONT",)


# The opt-in brief instruction: the same task in a few words, naming the answer format the model writes
# (the paper's text asks for list-of-lists and tuples even when the answer is the compact line).
BRIEF_CAMERA = {"all": "Six camera images: rear, rear-left, rear-right, front, front-left, front-right. ",
                "front": "One front camera image. "}
BRIEF_TASK = {
    "cm_fixed": "<task> Plan 3 s: ### traj-cm: 6 steps +dx,+dy in cm per 0.5 s; {codes}</task> ",
    "compact": "<task> Plan 3 s: ### traj-cm: {codes}6 steps dx,dy in cm per 0.5 s. </task> ",
    "canonical": ("<task> Plan 3 s. {reason}Answer {codes}### 3-second trajectory: "
                  "[(x1,y1), ..., (x6,y6)] in metres, one per 0.5 s. </task> "),
}
BRIEF_CODES = {"compact": "3 action codes, one per second; ", "cm_fixed": "3 action codes, one per second. ",
               "canonical": "### Correct action: 3 [LAT, LON] pairs, "}
BRIEF_COORDINATES = "x right, y forward, you at (0,0)."


def camera_sentence(options: PromptOptions) -> str:
    return (BRIEF_CAMERA if options.instruction == "brief" else CAMERA_SENTENCE)[options.views]


def brief_instruction(options: PromptOptions) -> str:
    ab = options.ablations
    codes = BRIEF_CODES[options.answer_format] if ab.meta_action else ""
    reason = "Reason about the objects first. " if ab.motion or ab.reasoning else ""
    return BRIEF_TASK[options.answer_format].format(codes=codes, reason=reason) + BRIEF_COORDINATES


def instruction_text(options: PromptOptions) -> str:
    """The constant part: task, action pool, coordinate instruction (no camera sentence)."""
    if options.instruction == "brief":
        return brief_instruction(options)
    ab = options.ablations
    task = (TASK_MOTION if ab.motion else "") + (TASK_REASONING if ab.reasoning else "") \
        + (TASK_META if ab.meta_action else "") + TASK_TRAJECTORY
    return f"<task> {task}</task> " + (ACTION_POOL if ab.meta_action else "") + COORDINATES[options.variant]


# ---------------------------------------------------------------- per-sample text
def _f(v: float) -> str:
    s = f"{float(v):.2f}"
    return "0.00" if s == "-0.00" else s


def _pt(p) -> str:
    return f"({_f(p[0])}, {_f(p[1])})"


def _valid_points(points, mask) -> list:
    m = np.asarray(mask, dtype=np.float64).reshape(len(points), -1)[:, 0] if len(points) else []
    return [p for p, keep in zip(points, m) if keep > 0]


def history_cm_steps(points, mask, fixed: bool = False) -> str:
    """The 2 s history as cm steps ``dx,dy;...`` (oldest first, the last one ends at the ego, (0, 0)).

    Positions are rounded to cm before differencing, like ``answer.format_compact``. A step is written only
    between two valid neighbours, so a missing waypoint never makes a 1 s step look like a 0.5 s one.
    """
    m = np.asarray(mask, dtype=np.float64).reshape(len(points), -1)[:, 0] if len(points) else np.zeros(0)
    cm = np.rint(np.vstack([np.asarray(points, dtype=np.float64).reshape(-1, 2), [[0.0, 0.0]]]) * 100)
    valid = np.append(m > 0, True)
    steps = [cm[i + 1] - cm[i] for i in range(len(cm) - 1) if valid[i] and valid[i + 1]]
    if not steps:
        return "none"
    return format_fixed_steps(steps) if fixed else format_cm_steps(steps)


def ego_text(record: dict, history_format: str = "waypoints") -> str:
    """Speed, acceleration, yaw rate, 2 s history (waypoints or cm steps), mission goal; two decimals.

    With ``cm_fixed`` the history and the velocity (one more cm step) come last, in the answer's own notation,
    so a copy of them sits at a fixed distance from the answer.
    """
    ego = record["ego"]
    state = (f"speed {_f(ego['speed_mps'])} m/s, acceleration {_f(ego['acceleration_mps2'])} m/s^2, "
             f"yaw rate {_f(ego['yaw_rate_radps'])} rad/s")
    mission = f"mission goal: {MISSION_TEXT.get(ego['mission_goal'], ego['mission_goal'])}"
    points, mask = record["ego_history"], record["ego_history_mask"]
    if history_format == "cm_fixed":
        velocity = format_fixed_steps([[0, round(float(ego["speed_mps"]) * 50)]])  # cm per 0.5 s along +y
        return (f"{state}, {mission}, 2-second history in cm steps per 0.5 s "
                f"{history_cm_steps(points, mask, fixed=True)}, velocity in cm per 0.5 s:{velocity}")
    if history_format == "cm_steps":
        hist_s = "2-second history in cm steps per 0.5 s " + history_cm_steps(points, mask)
    else:
        hist = _valid_points(points, mask)
        hist_s = "2-second history waypoints " + (format_trajectory(hist) if hist else "none")
    return f"{state}, {hist_s}, {mission}"


def _cls(o: dict) -> str:
    return o["cls"].replace("_", " ")


def perception_text(objects: list[dict], object_history: bool = False) -> str:
    """Key objects' class, BEV position and velocity (and 2 s history with ``object_history``)."""
    if not objects:
        return "none"
    parts = []
    for o in objects:
        s = f"{_cls(o)} at {_pt(o['position'])} with velocity {_pt(o['velocity'])} m/s"
        if object_history:
            hist = _valid_points(o["history"], o["history_mask"])
            s += f", past positions {format_trajectory(hist) if hist else 'none'}"
        parts.append(s)
    return "; ".join(parts)


def prediction_text(objects: list[dict]) -> str:
    """Key objects' 3 s futures (GT provider): the ``<prediction>`` section of the answer."""
    if not objects:
        return "no notable objects"
    parts = []
    for o in objects:
        fut = _valid_points(o.get("future") or [], o.get("future_mask") or [])
        tail = f"future waypoints {format_trajectory(fut)}" if fut else "future waypoints unknown"
        parts.append(f"{_cls(o)} at {_pt(o['position'])}: {tail}")
    return "; ".join(parts)


def sample_text(record: dict, options: PromptOptions) -> str:
    ab = options.ablations
    ego = (f"The current state information of the ego-vehicle is: {ego_text(record, options.history_format)}. "
           if ab.ego else "")
    objects = ("The current perceived notable objects are listed here: "
               f"{perception_text(record['objects'], options.object_history)}. " if ab.objects else "")
    return objects + ego if options.history_format == "cm_fixed" else ego + objects


# ---------------------------------------------------------------- messages
def user_message(record: dict, options: PromptOptions) -> dict:
    """The user turn in the generic message format; image items carry ``view``."""
    images = [{"type": "image", "view": v} for v in views_for(options)]
    if options.layout == "paper":
        text = camera_sentence(options) + sample_text(record, options) + instruction_text(options)
        return {"role": "user", "content": images + [{"type": "text", "text": text}]}
    per_sample = sample_text(record, options).rstrip()
    tail = [{"type": "text", "text": per_sample}] if per_sample else []
    if options.layout == "system":  # the constant text is the system turn (prompt_messages)
        return {"role": "user", "content": images + tail}
    return {"role": "user", "content": [{"type": "text", "text": constant_prefix(options)}] + images + tail}


def constant_prefix(options: PromptOptions) -> str:
    """The byte-identical leading text of every ``schema_first`` user turn (the ``system`` layout's system turn)."""
    return camera_sentence(options) + instruction_text(options)


def prompt_messages(record: dict, options: PromptOptions) -> list[dict]:
    """The prompt turns: the user turn, after a system turn holding the constant text with layout ``system``."""
    user = user_message(record, options)
    if options.layout != "system":
        return [user]
    return [{"role": "system", "content": [{"type": "text", "text": constant_prefix(options)}]}, user]


def answer_text(record: dict, options: PromptOptions, direct: bool | None = None) -> str:
    """The assistant answer; ``direct`` defaults to the record's own ``direct`` flag."""
    direct = record.get("direct", False) if direct is None else direct
    ab = options.ablations
    reasoning = record.get("reasoning") or {}
    compact = {"canonical": False, "compact": True, "cm_fixed": "cm_fixed"}[options.answer_format]
    text = format_answer(
        record["ego_future"], record["meta_actions"] if ab.meta_action or not compact else None,
        prediction=reasoning.get("prediction") if ab.motion else None,
        reasoning=reasoning.get("text") if ab.reasoning else None,
        direct=direct, compact=compact)
    if not ab.meta_action and not compact:
        text = text.replace(f"{ACTION_HEADER} {format_actions(record['meta_actions'])}\n\n", "", 1)
    return text


def conversation(record: dict, options: PromptOptions, direct: bool | None = None) -> list[dict]:
    return [*prompt_messages(record, options),
            {"role": "assistant", "content": [{"type": "text", "text": answer_text(record, options, direct)}]}]
