"""Reasoning-trace annotators (paper §3.2, appendix A.2).

* ``template`` (default, offline): writes the paper's three sections — potential effects, road and context,
  situation snapshot — from the structured scene. Marked ``template: true`` in the record. Always accepted.
* ``openai``: an OpenAI-compatible chat-completions client running appendix A's two prompts. The trace
  ``r = GPT(V, p)`` is accepted iff the verifier's meta-action ``a = GPT(V, r, p)`` equals any *cumulative*
  GT action. Retries with backoff on 429 / 5xx, a requests-per-minute limit and an on-disk cache keyed by the
  request JSON's hash, so a rerun pays nothing twice. The key comes only from ``OPENAI_API_KEY`` and is never
  written anywhere.
"""

from __future__ import annotations

import abc
import base64
import hashlib
import json
import math
import os
import re
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from llavida_core.bounds import MAX_NEW_TOKENS
from llavida_core.errors import UserError
from llavida_core.guard import answer_markup
from llavida_core.io import write_json

API_KEY_ENV = "OPENAI_API_KEY"
MAX_REPLY_BYTES = 4 * 2**20  # a chat completion of max_tokens is kilobytes; a 50 MB reply was read whole


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    """A redirect would re-send the Authorization header to wherever it points: refuse it."""

    def redirect_request(self, req, fp, code, msg, headers, newurl):
        raise UserError(f"annotator server {req.full_url} redirected (HTTP {code}) to {newurl}: refusing, the API "
                        f"key would follow; set base_url to the final address")


_OPENER = urllib.request.build_opener(_NoRedirect)


@dataclass
class AnnotatorInput:
    """What an annotator sees of one keyframe (the ego's knowledge plus GT labels for verification)."""

    sample_token: str
    ego: dict  # record["ego"]
    ego_text: str  # the prompt's ego string
    objects: list  # key-object record dicts, nearest first
    meta_actions: list  # per interval [[LAT, LON]]*3
    meta_actions_cumulative: list  # [[LAT, LON]]*3
    images: dict  # view -> absolute image path
    scene_description: str = ""
    location: str = ""
    selection_radius_m: float = 0.0
    x_right_positive: bool = True  # sign convention of the prompt variant


@dataclass
class Reasoning:
    text: str | None
    annotator: str
    accepted: bool
    template: bool = False
    verifier_action: list | None = None
    verifier_confidence: float | None = None

    def as_record(self, prediction: str | None) -> dict:
        return {"prediction": prediction, "text": self.text, "annotator": self.annotator, "accepted": self.accepted,
                "template": self.template, "verifier_action": self.verifier_action,
                "verifier_confidence": self.verifier_confidence}


@dataclass
class AnnotatorStats:
    annotated: int = 0
    accepted: int = 0
    rejected: int = 0
    requests: int = 0  # HTTP requests sent (not recorded in metadata: a cached rerun sends none)
    cache_hits: int = 0
    retries: int = 0

    def add(self, other: AnnotatorStats) -> None:
        for k in vars(self):
            setattr(self, k, getattr(self, k) + getattr(other, k))


class Annotator(abc.ABC):
    name: str

    def __init__(self) -> None:
        self.stats = AnnotatorStats()

    @abc.abstractmethod
    def annotate(self, inp: AnnotatorInput) -> Reasoning: ...

    def describe(self) -> dict:
        return {"name": self.name}


# ---------------------------------------------------------------- words
def _f(v: float) -> str:
    s = f"{float(v):.1f}"
    return "0.0" if s == "-0.0" else s


def _where(x: float, y: float) -> str:
    """Relative location in words from BEV (x right, y forward)."""
    lon = "ahead" if y > 2.0 else "behind" if y < -2.0 else "alongside"
    lat = "to my right" if x > 1.8 else "to my left" if x < -1.8 else "in my lane"
    return f"{_f(math.hypot(x, y))} m {lon} {lat}" if lon != "alongside" else f"{_f(abs(x))} m {lat}"


_LAT_WORDS = {"STRAIGHT": "keep straight", "VEER_LEFT": "veer slightly left", "VEER_RIGHT": "veer slightly right",
              "TURN_LEFT": "turn left", "TURN_RIGHT": "turn right", "CHANGE_LANE_LEFT": "change to the left lane",
              "CHANGE_LANE_RIGHT": "change to the right lane"}
_LON_WORDS = {"MAINTAIN": "hold my speed", "ACCELERATE": "speed up", "DECELERATE": "slow down",
              "BRAKE_TO_STOP": "brake to a stop", "REVERSE": "reverse"}
_MISSION = {"LEFT": "turn left", "RIGHT": "turn right", "FORWARD": "continue straight"}


def plan_words(actions: list) -> str:
    """Per-interval meta-actions as a plan sentence, merging repeated seconds."""
    phrases = []
    for lat, lon in actions:
        p = f"{_LAT_WORDS.get(lat, lat.lower())} and {_LON_WORDS.get(lon, lon.lower())}"
        if not phrases or phrases[-1] != p:
            phrases.append(p)
    return ", then ".join(phrases)


class TemplateAnnotator(Annotator):
    """Offline, deterministic: the three sections from the structured scene."""

    name = "template"

    def annotate(self, inp: AnnotatorInput) -> Reasoning:
        self.stats.annotated += 1
        self.stats.accepted += 1
        return Reasoning(self.text(inp), self.name, accepted=True, template=True)

    @staticmethod
    def text(inp: AnnotatorInput) -> str:
        ego_v = float(inp.ego["speed_mps"])
        effects = []
        for o in inp.objects[:5]:
            x, y = o["position"]
            vx, vy = o["velocity"]
            speed = math.hypot(vx, vy)
            cls = o["cls"].replace("_", " ")
            moving = f"moving at {_f(speed)} m/s" if speed > 0.5 else "stationary"
            line = f"The {cls} {_where(x, y)} is {moving}"
            if abs(x) <= 1.8 and y > 0:
                closing = vy - ego_v  # longitudinal speed relative to me
                line += ("; it is in my path and I am closing on it, so I keep a safe gap" if closing < -0.5
                         else "; it is in my path and the gap is stable")
            elif cls == "pedestrian" and math.hypot(x, y) < 15:
                line += "; it may step onto the road, so I stay ready to yield"
            elif speed > 0.5 and abs(x) < 6 and y < 0:
                line += "; it follows me and limits hard braking"
            effects.append(line + ".")
        if not effects:
            effects.append("No notable objects are close enough to affect my driving right now.")
        road = []
        desc = (inp.scene_description or "").strip()
        if desc:
            road.append(f"Scene notes: {desc.rstrip('.')}.")
        low = desc.lower()
        if "rain" in low:
            road.append("The road is likely wet, so braking distances are longer.")
        if "night" in low:
            road.append("It is night: visibility is reduced and glare is possible.")
        if inp.location:
            road.append(f"Location: {inp.location}.")
        if not road:
            road.append("No special road or weather conditions are known.")
        a = float(inp.ego["acceleration_mps2"])
        trend = "accelerating" if a > 0.3 else "decelerating" if a < -0.3 else "at a steady speed"
        n = len(inp.objects)
        snapshot = (f"I am driving at {_f(ego_v)} m/s, {trend}; my mission is to "
                    f"{_MISSION.get(inp.ego['mission_goal'], 'continue')}. "
                    f"{n} notable object{'s' if n != 1 else ''} within {_f(inp.selection_radius_m)} m. "
                    f"Plan: {plan_words(inp.meta_actions)}.")
        return ("1) Potential effects\n   " + "\n   ".join(effects) + "\n\n2) Road & Contextual Factors\n   "
                + "\n   ".join(road) + "\n\n3) Situation Snapshot\n   " + snapshot)


# ---------------------------------------------------------------- appendix A prompts
GEN_SYSTEM = (
    "You are an autonomous-driving vision analyst.\n"
    "Think step-by-step like an experienced human driver observing the surroundings. "
    "Output ONLY the three numbered sections below. Do NOT prescribe steering or speed commands."
)


def generation_user_prompt(x_right_positive: bool = True) -> str:
    """Appendix A's task + few-shot text. The paper's example puts the rear-right cyclist at negative x, the
    opposite of its own coordinate sentence; with ``x_right_positive`` (our default) the example's lateral
    signs are flipped and the convention is stated; otherwise the text is verbatim."""
    if x_right_positive:
        coords = ("All coordinates are given in a 2-D egocentric plane: x lateral (positive to the right), "
                  "y longitudinal (positive forward), metres; I am at (0, 0).")
        car, car_to, cyclist = "(-3.2, 30.0)", "(-3.1, 28.0)", "(1.5, -20.0)"
    else:
        coords = "All coordinates are given in a 2-D egocentric plane..."
        car, car_to, cyclist = "(3.2, 30.0)", "(3.1, 28.0)", "(-1.5, -20.0)"
    return f"""\
### Task
From the inputs (six surround-view images, ego state, and a key-object summary),
produce a concise situation report with three numbered sections:

1) Potential effects - effects caused by the positions and movements of notable objects.
2) Road & Contextual Factors - lane geometry, surface condition, visibility, occlusions,
   traffic signs, traffic lights, road signs, etc.
3) Situation Snapshot - what the driver's "mental picture" looks like now and possible driving plans.

### Few-shot Example

Camera Views (sample):
- front-left: parked cars at curb
- front: blue sedan 30 m ahead, braking
- front-right: clear sidewalk
- back-left: black SUV closing in left lane
- back: clear
- back-right: cyclist 20 m behind

Key-Object Summary (sample):
{coords}
Notable objects:
 1. A car currently at {car} and expected to move toward {car_to}.
 2. A cyclist currently at {cyclist} and expected to remain roughly stationary.

Model Output (human-style chain of thought)
1) Potential effects
   The SUV is gaining on the sedan and may cut into my lane to avoid slowing.
   If the SUV merges, my forward gap shrinks; leave room to brake or change lanes.
   The cyclist poses minimal immediate risk but occupies a potential escape route to the right.
   Parked cars on the front-left restrict lateral escape; mirrors show no vehicles in the blind spot.

2) Road & Contextual Factors
   Dry pavement, lane markings clear; no work zones or debris visible.
   Morning sun low on horizon may cause glare for oncoming traffic.
   Road remains straight for ~200 m; an overpass ahead may create a brief shadowed section.

3) Situation Snapshot
   I am following a blue sedan that is braking; the left lane has a black SUV closing quickly;
   the right-rear cyclist remains steady; the road ahead appears straight and clear.

---
Analyse the new scene below:
"""


VERIFY_SYSTEM = """
You are an autonomous-driving assistant.
Input: key-object description + reasoning context + ego state and speed + camera images.
Task: decide what the ego vehicle should do from the lateral and longitudinal aspects.

Output format (no extra text):
(['<LATERAL>', '<LONGITUDINAL>'], <CONFIDENCE>)    # confidence in [0, 5]

Allowed meta-actions
- Lateral: VEER_LEFT | VEER_RIGHT | STRAIGHT | TURN_LEFT | TURN_RIGHT
- Longitudinal: ACCELERATE | MAINTAIN | DECELERATE | BRAKE_TO_STOP

Decision rules
1. Avoid collisions with other objects; keep safe gaps.
2. Stay on drivable surface.
3. Keep reasonable speed when the road is clear.
4. Turn at low speed while decelerating.

Considerations (IMPORTANT)
- Lateral:
  a) Check roadway geometry first. If the main lane curves ahead, select the action that
     follows the curve (never output STRAIGHT in this case).
  b) Then account for pedestrians, vehicles, or other obstacles and steer to avoid
     any potential collision.
- Longitudinal:
  a) Begin with the current speed.
  b) Decide on a change:
     - If the vehicle is moving too slowly for conditions, ACCELERATE.
     - If it is too fast or needs extra margin, DECELERATE.
     - Otherwise, MAINTAIN the present speed.
""".strip()

_CLASS_ARTICLE = {"pedestrian": "A pedestrian", "bicycle": "A cyclist", "motorcycle": "A motorcyclist"}


def objects_summary(objects: list, x_right_positive: bool = True) -> str:
    """The key-object paragraph of appendix A (current position and where the GT future ends)."""
    head = ("All coordinates are given in a 2-D egocentric plane: x lateral (positive to the right), y longitudinal "
            "(positive forward), metres; I am at (0, 0)." if x_right_positive
            else "All coordinates are given in a 2-D egocentric plane...")
    sign = 1.0 if x_right_positive else -1.0
    lines = [head, "Notable objects:"]
    for n, o in enumerate(objects, 1):
        x, y = o["position"]
        who = _CLASS_ARTICLE.get(o["cls"], f"A {o['cls'].replace('_', ' ')}")
        fut = [p for p, m in zip(o.get("future") or [], o.get("future_mask") or []) if m]
        if fut and math.hypot(fut[-1][0] - x, fut[-1][1] - y) > 1.0:
            where = f"expected to move toward ({_f(sign * fut[-1][0])}, {_f(fut[-1][1])})"
        else:
            where = "expected to remain roughly stationary"
        lines.append(f" {n}. {who} currently at ({_f(sign * x)}, {_f(y)}) and {where}.")
    if not objects:
        lines.append(" (none)")
    return "\n".join(lines)


def _data_url(path: Path) -> str:
    if not path.is_file():
        raise UserError(f"camera image not found: {path}")
    mime = "image/png" if path.suffix.lower() == ".png" else "image/jpeg"
    return f"data:{mime};base64,{base64.b64encode(path.read_bytes()).decode('ascii')}"


def generation_messages(inp: AnnotatorInput, add_images: bool = True) -> list[dict]:
    user = [{"type": "text", "text": generation_user_prompt(inp.x_right_positive)},
            {"type": "text", "text": "Camera Views:"}]
    for view, path in inp.images.items():
        if add_images:
            user.append({"type": "text", "text": f"{view}:"})
            user.append({"type": "image_url", "image_url": {"url": _data_url(Path(path))}})
        else:
            user.append({"type": "text", "text": f"{view}: {Path(path).name}"})
    user += [{"type": "text", "text": "\nEgo state:"}, {"type": "text", "text": inp.ego_text},
             {"type": "text", "text": "\nKey-Object Summary:"},
             {"type": "text", "text": objects_summary(inp.objects, inp.x_right_positive)}]
    return [{"role": "system", "content": GEN_SYSTEM}, {"role": "user", "content": user},
            {"role": "assistant", "content": "Step-by-step reasoning:"}]


def verification_messages(inp: AnnotatorInput, reasoning: str, add_images: bool = True) -> list[dict]:
    user = [{"type": "text", "text": f"Key object description:\n{objects_summary(inp.objects, inp.x_right_positive)}"},
            {"type": "text", "text": f"Reasoning context:\n{reasoning}"},
            {"type": "text", "text": f"Ego state: {inp.ego_text}"},
            {"type": "text", "text": f"Ego speed: {float(inp.ego['speed_mps']):.2f} m/s"}]
    if add_images:
        user.append({"type": "text", "text": "Camera Views:"})
        for view, path in inp.images.items():
            user.append({"type": "text", "text": f"{view}:"})
            user.append({"type": "image_url", "image_url": {"url": _data_url(Path(path))}})
    return [{"role": "system", "content": [{"type": "text", "text": VERIFY_SYSTEM}]},
            {"role": "user", "content": user},
            {"role": "assistant", "content": [{"type": "text", "text": "Meta-action and confidence:"}]}]


_VERDICT_RE = re.compile(r"\[\s*['\"]([A-Z_]+)['\"]\s*,\s*['\"]([A-Z_]+)['\"]\s*\]\s*(?:,\s*([0-9]+(?:\.[0-9]+)?))?")


def parse_verdict(text: str) -> tuple[list | None, float | None]:
    """``(['LAT', 'LON'], CONF)`` -> (``[LAT, LON]``, conf); (None, None) when absent."""
    m = _VERDICT_RE.search(text or "")
    if not m:
        return None, None
    return [m.group(1), m.group(2)], (float(m.group(3)) if m.group(3) else None)


def accept(verdict: list | None, cumulative_gt: list) -> bool:
    """Paper A.1: accepted iff the verifier's action matches *any* cumulative GT action [0 -> t]."""
    return verdict is not None and any(list(verdict) == list(gt) for gt in cumulative_gt)


# ---------------------------------------------------------------- client
class OpenAIOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    model: str = "gpt-4o"
    base_url: str = "https://api.openai.com/v1"
    temperature: float = Field(0.0, ge=0, le=2)  # the API's range
    max_tokens: int = Field(800, ge=1, le=MAX_NEW_TOKENS)
    requests_per_minute: float = Field(60.0, ge=0, le=1e6)  # 0: no rate limit
    max_retries: int = Field(5, ge=0, le=100)
    backoff_s: float = Field(2.0, ge=0, le=3600)  # first retry wait; doubles each time
    timeout_s: float = Field(120.0, gt=0, le=3600)
    add_images: bool = True
    cache_dir: str | None = None  # default DS/.cache/annotator


@dataclass
class ChatClient:
    """Minimal chat-completions client (urllib): cache, rate limit, retries."""

    options: OpenAIOptions
    cache_dir: Path
    stats: AnnotatorStats = field(default_factory=AnnotatorStats)
    _last_request: float = field(default=-1e18, repr=False)

    def __post_init__(self) -> None:
        key = os.environ.get(API_KEY_ENV, "")
        if not key:
            raise UserError(f"the openai annotator needs the environment variable {API_KEY_ENV}")
        self._key = key

    def complete(self, messages: list[dict]) -> str:
        body = {"model": self.options.model, "messages": messages, "temperature": self.options.temperature,
                "max_tokens": self.options.max_tokens}
        raw = json.dumps(body, sort_keys=True, separators=(",", ":")).encode("utf-8")
        digest = hashlib.sha256(raw).hexdigest()
        cached = self.cache_dir / digest[:2] / f"{digest}.json"
        if cached.is_file():
            try:
                content = json.loads(cached.read_text(encoding="utf-8"))["content"]
                if isinstance(content, str):
                    self.stats.cache_hits += 1
                    return content
            except (json.JSONDecodeError, KeyError, TypeError, UnicodeDecodeError):
                pass  # a broken cache entry is refetched
        content = self._post(raw)
        write_json(cached, {"model": self.options.model, "content": content})
        return content

    def _wait_rate_limit(self) -> None:
        if self.options.requests_per_minute <= 0:
            return
        gap = 60.0 / self.options.requests_per_minute
        wait = self._last_request + gap - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        self._last_request = time.monotonic()

    def _post(self, raw: bytes) -> str:
        url = self.options.base_url.rstrip("/") + "/chat/completions"
        last = ""
        for attempt in range(self.options.max_retries + 1):
            if attempt:
                self.stats.retries += 1
                time.sleep(self.options.backoff_s * 2 ** (attempt - 1))
            self._wait_rate_limit()
            req = urllib.request.Request(url, data=raw, method="POST", headers={
                "Content-Type": "application/json", "Authorization": f"Bearer {self._key}"})
            self.stats.requests += 1
            try:
                with _OPENER.open(req, timeout=self.options.timeout_s) as resp:
                    body = resp.read(MAX_REPLY_BYTES + 1)
                if len(body) > MAX_REPLY_BYTES:
                    raise UserError(f"annotator reply from {url} is over {MAX_REPLY_BYTES // 2**20} MB: refusing it")
                payload = json.loads(body.decode("utf-8"))
                content = payload["choices"][0]["message"]["content"]
                if content is None:
                    return ""
                if not isinstance(content, str):
                    raise TypeError("content is not a string")
                return content
            except urllib.error.HTTPError as err:
                last = f"HTTP {err.code}"
                if err.code != 429 and err.code < 500:
                    raise UserError(f"annotator request to {url} failed: HTTP {err.code} {err.reason}") from None
            except (urllib.error.URLError, TimeoutError, ConnectionError) as err:
                last = f"{type(err).__name__}: {getattr(err, 'reason', err)}"
            except (json.JSONDecodeError, UnicodeDecodeError, KeyError, IndexError, TypeError):
                last = "a response that is not a chat completion"
        raise UserError(f"annotator request to {url} failed after {self.options.max_retries + 1} tries ({last})")


class OpenAIAnnotator(Annotator):
    """Appendix A's generation + verification prompts against an OpenAI-compatible server."""

    name = "openai"

    def __init__(self, options: OpenAIOptions, cache_dir: Path) -> None:
        super().__init__()
        self.options = options
        self.client = ChatClient(options, Path(options.cache_dir) if options.cache_dir else Path(cache_dir),
                                 self.stats)

    def describe(self) -> dict:
        return {"name": self.name, "model": self.options.model, "temperature": self.options.temperature,
                "max_tokens": self.options.max_tokens, "add_images": self.options.add_images}

    def annotate(self, inp: AnnotatorInput) -> Reasoning:
        self.stats.annotated += 1
        text = self.client.complete(generation_messages(inp, self.options.add_images)).strip()
        # answer markup would close <think> early and plant a trajectory in the label: never stored, whatever
        # on_rejected says (the rule every text source follows, llavida_core/guard.py)
        if answer_markup(text) is not None:
            self.stats.rejected += 1
            return Reasoning(None, self.name, accepted=False)
        verdict_text = self.client.complete(verification_messages(inp, text, self.options.add_images))
        verdict, conf = parse_verdict(verdict_text)
        ok = accept(verdict, inp.meta_actions_cumulative)
        self.stats.accepted += ok
        self.stats.rejected += not ok
        return Reasoning(text, self.name, accepted=ok, verifier_action=verdict, verifier_confidence=conf)


OnRejected = Literal["drop", "direct", "keep"]
