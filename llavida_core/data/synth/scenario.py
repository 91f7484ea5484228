"""Scripted scenes: the ego's manoeuvres (a kinematic bicycle model) and the other agents.

A scene is 40 keyframes at 2 Hz (t = 0 .. 19.5 s). The ego follows a speed profile and a road whose
reference line bends where the script turns; a pure-pursuit controller steers a rear-axle kinematic
bicycle integrated at 100 Hz, so poses, speed, acceleration, steering and yaw rate agree like a real car's.
Agents move in Frenet coordinates of the same road and never overlap the ego or each other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from llavida_core.data.synth import road as road_mod
from llavida_core.data.synth.rig import EGO_CENTRE_AHEAD_M, EGO_LENGTH_M, EGO_WIDTH_M, WHEELBASE_M

N_KEYFRAMES = 40
KEYFRAME_DT = 0.5
SCENE_END_S = (N_KEYFRAMES - 1) * KEYFRAME_DT  # 19.5
SIM_DT = 0.01
SIM_T0, SIM_T1 = -1.0, SCENE_END_S + 1.0  # the CAN bus covers a little more than the keyframes
AGENT_DT = 0.1  # agent states and the overlap checks run at 10 Hz
ANNOTATION_RANGE_M = 50.0
MAX_STEER_RAD = 0.61
BRAKE_ONSET_S = 0.6


@dataclass
class Phase:
    """One scripted manoeuvre with its window (seconds after the first keyframe)."""

    manoeuvre: str
    t_start: float
    t_end: float
    expected: dict = field(default_factory=dict)

    @property
    def axis(self) -> str:
        return "longitudinal" if self.manoeuvre in LONGITUDINAL_MANOEUVRES else "lateral"


LONGITUDINAL_MANOEUVRES = ("cruise", "accelerate", "decelerate", "brake_to_stop", "stand_still")


@dataclass
class Script:
    template: str
    v0: float
    ramps: list  # [(t_start, t_end, v_target)]
    turns: list  # [(t_start, +1 left / -1 right, radius_m)]
    lane_changes: list  # [(t_start, duration_s, +1 left / -1 right)]
    lead_vehicle: bool = False
    stopped_obstacle: bool = False
    bend: tuple | None = None  # (t_start, angle_rad signed, radius_m): a gentle curve of the road


@dataclass
class EgoTrack:
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    steer: np.ndarray  # road-wheel angle, rad, left positive
    yaw_rate: np.ndarray
    s: np.ndarray  # Frenet of the rear axle
    d: np.ndarray

    def index(self, t: float) -> int:
        return round((t - SIM_T0) / SIM_DT)


@dataclass
class Agent:
    key: str
    category: str
    size: tuple[float, float, float]  # w, l, h
    kind: str  # parked | traffic | oncoming | walking | standing | cyclist | static | lead | obstacle
    s: np.ndarray  # at the 10 Hz agent grid
    d: np.ndarray
    yaw_offset: float  # added to the road tangent (pi: against the road direction)
    color: tuple[int, int, int] = (128, 128, 128)
    moving: bool = True


@dataclass
class Scene:
    name: str
    template: str
    road: road_mod.Road
    ego: EgoTrack
    agents: list
    phases: list
    script: Script
    offsets: object  # s -> lateral offset of the ego's lane
    notes: dict = field(default_factory=dict)


# ---------------------------------------------------------------- templates ---------------------------

def _u(rng, lo, hi) -> float:
    return float(rng.uniform(lo, hi))


def _keyframe(t: float) -> float:
    """Lane changes start on a keyframe: the 1-s interval from there holds the steepest heading change."""
    return math.ceil(t * 2.0) / 2.0


def _t_turn_left(rng) -> Script:
    v = _u(rng, 7.5, 8.5)
    t_turn = _u(rng, 4.0, 6.0)
    return Script("turn_left", v, ramps=[], turns=[(t_turn, +1, _u(rng, 16.0, 19.0))], lane_changes=[],
                  lead_vehicle=bool(rng.random() < 0.5))


def _t_brake(rng) -> Script:
    v = _u(rng, 9.0, 11.0)
    t_lc = _keyframe(_u(rng, 1.5, 3.0))
    # The stop falls on a keyframe, so the 1-s interval around it is BRAKE_TO_STOP however speed is
    # estimated from the 2 Hz poses (central, backward or forward differences).
    t_stop = float(rng.choice([13.5, 14.0, 14.5, 15.0]))
    decel = _u(rng, 2.3, 2.8)
    t_brake = t_stop - BRAKE_ONSET_S / 2 - v / decel
    return Script("brake_to_stop", v, ramps=[(t_brake, t_stop, 0.0)], turns=[],
                  lane_changes=[(t_lc, _u(rng, 2.4, 3.0), -1)], stopped_obstacle=True)


def _t_turn_right(rng) -> Script:
    t_go = _u(rng, 0.5, 1.5)
    v = _u(rng, 6.0, 7.0)
    t_acc_end = t_go + _u(rng, 3.5, 4.5)
    t_turn = t_acc_end + _u(rng, 1.0, 2.0)
    return Script("turn_right", 0.0, ramps=[(t_go, t_acc_end, v)], turns=[(t_turn, -1, _u(rng, 12.0, 14.5))],
                  lane_changes=[], lead_vehicle=False)


def _t_lane_change_left(rng) -> Script:
    v = _u(rng, 10.0, 12.0)
    t_lc = _keyframe(_u(rng, 4.0, 7.0))
    t_dec = _u(rng, 13.0, 14.5)
    return Script("lane_change_left", v, ramps=[(t_dec, t_dec + _u(rng, 3.0, 4.0), v - _u(rng, 3.0, 5.0))],
                  turns=[], lane_changes=[(t_lc, _u(rng, 2.4, 3.0), +1)])


def _t_accelerate(rng) -> Script:
    v0 = _u(rng, 2.0, 4.0)
    t_a = _u(rng, 2.0, 4.0)
    t_a_end = t_a + _u(rng, 5.0, 7.0)
    t_lc = _keyframe(t_a_end + 1.5)
    lcs = [(t_lc, 2.6, -1)] if t_lc + 2.6 < SCENE_END_S - 0.5 else []
    return Script("accelerate", v0, ramps=[(t_a, t_a_end, _u(rng, 11.0, 13.0))], turns=[], lane_changes=lcs,
                  lead_vehicle=bool(rng.random() < 0.5))


def _t_cruise(rng) -> Script:
    v = _u(rng, 7.0, 13.0)
    side = 1 if rng.random() < 0.5 else -1
    # A bend at ~10 deg/s: the VEER_* band of the meta-action rules.
    radius = v / math.radians(_u(rng, 9.0, 12.0))
    return Script("cruise", v, ramps=[], turns=[], lane_changes=[], lead_vehicle=True,
                  bend=(_u(rng, 6.0, 9.0), side * math.radians(_u(rng, 30.0, 40.0)), radius))


TEMPLATES = (_t_turn_left, _t_brake, _t_turn_right, _t_lane_change_left, _t_accelerate, _t_cruise)
TEMPLATE_NAMES = ("turn_left", "brake_to_stop", "turn_right", "lane_change_left", "accelerate", "cruise")


# ---------------------------------------------------------------- ego -----------------------------------

def speed_profile(script: Script, t: np.ndarray) -> np.ndarray:
    """Speed at times ``t``: constant between ramps, cosine-shaped ramps (bounded jerk)."""
    v = np.full_like(t, script.v0, dtype=float)
    v_prev = script.v0
    for a, b, target in script.ramps:
        if target <= 0.0:
            # Braking to a stop: the deceleration builds up over BRAKE_ONSET_S, then stays constant to the stop.
            decel = v_prev / (b - a - BRAKE_ONSET_S / 2)
            tau = np.clip(t - a, 0.0, b - a)
            lost = np.where(tau < BRAKE_ONSET_S, decel * tau ** 2 / (2 * BRAKE_ONSET_S),
                            decel * (tau - BRAKE_ONSET_S / 2))
            ramp = np.maximum(0.0, v_prev - lost)
        else:
            f = np.clip((t - a) / (b - a), 0.0, 1.0)
            ramp = v_prev + (target - v_prev) * (1.0 - np.cos(np.pi * f)) / 2.0
        v = np.where(t >= a, ramp, v)
        v_prev = target
    return v


def _arc_length(t: np.ndarray, v: np.ndarray) -> np.ndarray:
    s = np.concatenate([[0.0], np.cumsum((v[1:] + v[:-1]) / 2 * np.diff(t))])
    i0 = round((0.0 - t[0]) / (t[1] - t[0]))
    return s - s[i0]


class _Offsets:
    """Lateral offset of the ego's lane as a function of s (lane changes are cosine blends)."""

    def __init__(self, changes):
        self.changes = changes  # [(s_a, s_b, delta)]

    def __call__(self, s: float) -> float:
        d = 0.0
        for s_a, s_b, delta in self.changes:
            if s >= s_b:
                d += delta
            elif s > s_a:
                d += delta * (1.0 - math.cos(math.pi * (s - s_a) / (s_b - s_a))) / 2.0
        return d


def simulate_ego(script: Script, rng) -> tuple[road_mod.Road, EgoTrack, list, _Offsets]:
    t = np.round(np.arange(SIM_T0, SIM_T1 + SIM_DT / 2, SIM_DT), 6)
    v = speed_profile(script, t)
    s_nom = _arc_length(t, v)

    def s_at(time: float) -> float:
        return float(np.interp(time, t, s_nom))

    def t_at(s_val: float) -> float:
        return float(np.interp(s_val, s_nom, t))

    phases: list[Phase] = []
    segments = []
    for t_a, side, radius in script.turns:
        length = radius * math.pi / 2
        s_a = s_at(t_a)
        segments.append((s_a, length, side / radius))
        name = "turn_left" if side > 0 else "turn_right"
        phases.append(Phase(name, t_a, t_at(s_a + length),
                            {"lateral": "TURN_LEFT" if side > 0 else "TURN_RIGHT", "yaw_change_deg": side * 90.0}))
    if script.bend is not None:
        t_a, angle, radius = script.bend
        s_a = s_at(t_a)
        segments.append((s_a, abs(angle) * radius, math.copysign(1.0 / radius, angle)))
        name = "veer_left" if angle > 0 else "veer_right"
        phases.append(Phase(name, t_a, t_at(s_a + abs(angle) * radius),
                            {"lateral": "VEER_LEFT" if angle > 0 else "VEER_RIGHT",
                             "yaw_change_deg": math.degrees(angle)}))
    changes = []
    for t_a, dur, side in script.lane_changes:
        changes.append((s_at(t_a), s_at(t_a + dur), side * road_mod.LANE_WIDTH_M))
        name = "lane_change_left" if side > 0 else "lane_change_right"
        # In the first 1-s interval a 2.4-3 s lane change turns the heading by 5-12 deg: VEER by the paper's
        # rules (the second half turns back: the opposite VEER or STRAIGHT); CHANGE_LANE_* (the named
        # extension) needs the lateral displacement of a longer window.
        phases.append(Phase(name, t_a, t_a + dur, {
            "lateral_any_of": ["VEER_LEFT" if side > 0 else "VEER_RIGHT",
                               "CHANGE_LANE_LEFT" if side > 0 else "CHANGE_LANE_RIGHT"],
            "interval": [t_a, t_a + 1.0], "lateral_offset_m": side * road_mod.LANE_WIDTH_M}))
    offsets = _Offsets(changes)

    v_prev = script.v0
    for a, b, target in script.ramps:
        if target <= 0.05:
            phases.append(Phase("brake_to_stop", a, b, {
                "longitudinal": "DECELERATE", "longitudinal_at_end": "BRAKE_TO_STOP", "stop_time": b,
                "brake_to_stop_interval": [b - 0.5, b + 0.5]}))
            if b < SCENE_END_S:
                phases.append(Phase("stand_still", b, SCENE_END_S, {"speed_mps": 0.0}))
        elif target > v_prev:
            phases.append(Phase("accelerate", a, b, {"longitudinal": "ACCELERATE"}))
        else:
            phases.append(Phase("decelerate", a, b, {"longitudinal": "DECELERATE"}))
        v_prev = target
    if script.v0 <= 0.05 and script.ramps:
        phases.append(Phase("stand_still", 0.0, script.ramps[0][0], {"speed_mps": 0.0}))

    heading0 = _u(rng, -math.pi, math.pi)
    x0, y0 = _u(rng, 300.0, 1800.0), _u(rng, 300.0, 1800.0)
    s_end = float(s_nom[-1])
    road = road_mod.build_road(x0, y0, heading0, sorted(segments), s_before=320.0, s_after=520.0 + s_end)
    ego = _integrate(road, offsets, t, v, s_nom)
    phases.sort(key=lambda p: (p.t_start, p.manoeuvre))
    phases = _fill_cruise(phases, v, t)
    return road, ego, phases, offsets


def _fill_cruise(phases: list, v: np.ndarray, t: np.ndarray) -> list:
    """Label the longitudinal gaps between ramps as cruise (constant speed, driving)."""
    busy = sorted((p.t_start, p.t_end) for p in phases
                  if p.manoeuvre in ("accelerate", "decelerate", "brake_to_stop", "stand_still"))
    out = list(phases)
    cursor = 0.0
    for a, b in busy + [(SCENE_END_S, SCENE_END_S)]:
        if a - cursor >= 1.0:
            speed = float(np.interp((a + cursor) / 2, t, v))
            if speed > 0.5:
                out.append(Phase("cruise", cursor, a, {"longitudinal": "MAINTAIN"}))
        cursor = max(cursor, b)
    out.sort(key=lambda p: (p.t_start, p.manoeuvre))
    return out


def _integrate(road, offsets, t, v, s_nom) -> EgoTrack:
    n = len(t)
    xs, ys, yaws, steers, ss, ds = (np.empty(n) for _ in range(6))
    sp = float(s_nom[0])
    x, y, yaw = road.point(sp, offsets(sp))
    L = WHEELBASE_M
    for k in range(n):
        vk = float(v[k])
        px, py, ph = road.point(sp)
        sp += (x - px) * math.cos(ph) + (y - py) * math.sin(ph)
        px, py, ph = road.point(sp)
        d_here = -(x - px) * math.sin(ph) + (y - py) * math.cos(ph)
        look = max(2.5, 0.5 * vk)
        sl = sp + look
        tx, ty, _ = road.point(sl, offsets(sl))
        alpha = math.atan2(ty - y, tx - x) - yaw
        dist = math.hypot(tx - x, ty - y)
        steer = math.atan2(2.0 * L * math.sin(alpha), dist)
        steer = min(MAX_STEER_RAD, max(-MAX_STEER_RAD, steer))
        xs[k], ys[k], yaws[k], steers[k], ss[k], ds[k] = x, y, yaw, steer, sp, d_here
        # Midpoint step of the rear-axle kinematic bicycle.
        yaw_rate = vk * math.tan(steer) / L
        mid = yaw + 0.5 * yaw_rate * SIM_DT
        x += vk * math.cos(mid) * SIM_DT
        y += vk * math.sin(mid) * SIM_DT
        yaw += yaw_rate * SIM_DT
    accel = np.gradient(v, t)
    yaw_rate = v * np.tan(steers) / L
    return EgoTrack(t=t, x=xs, y=ys, yaw=yaws, speed=v.copy(), accel=accel, steer=steers, yaw_rate=yaw_rate,
                    s=ss, d=ds)


# ---------------------------------------------------------------- agents --------------------------------

# (w, l, h) means of nuScenes boxes, metres.
SIZES = {
    "vehicle.car": (1.95, 4.62, 1.73),
    "vehicle.truck": (2.51, 6.93, 2.84),
    "vehicle.bus.rigid": (2.95, 11.19, 3.47),
    "vehicle.motorcycle": (0.77, 2.11, 1.47),
    "vehicle.bicycle": (0.62, 1.72, 1.6),
    "human.pedestrian.adult": (0.67, 0.73, 1.77),
    "human.pedestrian.child": (0.52, 0.51, 1.32),
    "movable_object.trafficcone": (0.41, 0.41, 1.07),
    "movable_object.barrier": (2.53, 0.50, 0.98),
}
VEHICLE_MIX = (("vehicle.car", 0.78), ("vehicle.truck", 0.1), ("vehicle.bus.rigid", 0.05),
               ("vehicle.motorcycle", 0.07))
# Share of the density by behaviour: roughly nuScenes' mix of annotations near the ego.
GROUPS = (("parked", 0.18), ("traffic", 0.22), ("oncoming", 0.12), ("walking", 0.2), ("standing", 0.13),
          ("cyclist", 0.06), ("static", 0.09))
CAR_COLORS = ((200, 40, 40), (40, 70, 190), (230, 230, 230), (30, 30, 30), (150, 150, 155), (210, 180, 40),
              (60, 130, 60), (120, 60, 20))


def _choice(rng, mix):
    names = [m[0] for m in mix]
    p = np.array([m[1] for m in mix], dtype=float)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def _size(rng, category: str) -> tuple[float, float, float]:
    w, l, h = SIZES[category]
    jitter = rng.normal(0.0, 0.04, 3)
    return (round(w * (1 + jitter[0]), 3), round(l * (1 + jitter[1]), 3), round(h * (1 + jitter[2]), 3))


def _offset_ok(d: float, script: Script) -> bool:
    """Keep offsets off the inner side of a tight turn (the offset curve degenerates near the centre)."""
    for _, side, radius in script.turns:
        if side * d > 0.8 * radius:
            return False
    return True


class _Occupancy:
    """Frenet boxes of everything placed so far on the 10 Hz grid, to refuse overlapping agents."""

    def __init__(self, n_t: int):
        self.s_lo = np.empty((0, n_t))
        self.s_hi = np.empty((0, n_t))
        self.d_lo = np.empty((0, n_t))
        self.d_hi = np.empty((0, n_t))
        self.ego = None

    def boxes(self, s, d, half_l, half_w):
        s = np.asarray(s, dtype=float)
        d = np.broadcast_to(np.asarray(d, dtype=float), s.shape)
        return s - half_l, s + half_l, d - half_w, d + half_w

    def set_ego(self, s_e, d_e):
        c = s_e + EGO_CENTRE_AHEAD_M
        self.ego = self.boxes(c, d_e, EGO_LENGTH_M / 2 + 1.5, EGO_WIDTH_M / 2 + 0.6)

    def free(self, box, valid) -> bool:
        s_lo, s_hi, d_lo, d_hi = box
        e_slo, e_shi, e_dlo, e_dhi = self.ego
        hit_ego = (s_hi > e_slo) & (s_lo < e_shi) & (d_hi > e_dlo) & (d_lo < e_dhi) & valid
        if hit_ego.any():
            return False
        if len(self.s_lo) == 0:
            return True
        m = 0.3
        hit = ((s_hi + m > self.s_lo) & (s_lo - m < self.s_hi) & (d_hi + m > self.d_lo) & (d_lo - m < self.d_hi)
               & valid)
        return not hit.any()

    def add(self, box, valid):
        big = 1e9  # times where the agent is off the road line: never overlaps
        s_lo, s_hi, d_lo, d_hi = (np.where(valid, b, big) for b in box)
        self.s_lo = np.vstack([self.s_lo, s_lo])
        self.s_hi = np.vstack([self.s_hi, s_hi])
        self.d_lo = np.vstack([self.d_lo, d_lo])
        self.d_hi = np.vstack([self.d_hi, d_hi])


def _scripted_agents(script: Script, ego: EgoTrack, offsets, s_e, add, rng) -> dict:
    """The agents the script asks for (the stopped car the ego brakes for and its queue, a lead vehicle), placed
    with ``add`` before the others; returns their notes."""
    notes: dict = {}
    if script.stopped_obstacle:
        # The car the ego brakes for: stopped in the ego's final lane, a few metres ahead of its stop point.
        s_stop = float(ego.s[-1])
        d_final = offsets(s_stop)
        gap = _u(rng, 2.0, 4.0)
        category = "vehicle.car"
        l_car = SIZES[category][1]
        s_obs = s_stop + EGO_CENTRE_AHEAD_M + EGO_LENGTH_M / 2 + gap + l_car / 2
        a = add("obstacle", category, s_obs, d_final, 0.0, moving=False, color=(200, 40, 40), force=True)
        notes["obstacle"] = {"agent": a.key, "gap_m": round(gap, 3), "s_m": round(s_obs - s_stop, 3)}
        # A queue: a second stopped car in front of it.
        add("obstacle", "vehicle.car", s_obs + l_car + _u(rng, 1.5, 3.0) + 0.1, d_final, 0.0, moving=False)
    if script.lead_vehicle:
        gap = _u(rng, 9.0, 15.0)
        s_lead = s_e + EGO_CENTRE_AHEAD_M + EGO_LENGTH_M / 2 + gap + SIZES["vehicle.car"][1] / 2
        a = add("lead", "vehicle.car", s_lead, offsets(0.0), 0.0, moving=True)
        if a is not None:
            notes["lead_vehicle"] = {"agent": a.key, "gap_m": round(gap, 3)}
    return notes


def _agent_color(kind: str, category: str, rng):
    """Render colour of a sampled agent (None: a random car colour, drawn by ``add``)."""
    if kind in ("walking", "standing"):
        return ((60, 60, 140), (150, 40, 40), (40, 110, 60), (90, 90, 90))[int(rng.integers(4))]
    if kind == "static":
        return (255, 120, 0) if category.endswith("trafficcone") else (200, 200, 200)
    if kind == "cyclist":
        return (20, 160, 170)
    return None


def place_agents(script: Script, road, ego: EgoTrack, offsets, density: int, rng) -> tuple[list, dict]:
    """Agents of the scene. ``density``: about how many stand within ANNOTATION_RANGE_M of the ego."""
    t_grid = np.round(np.arange(0.0, SCENE_END_S + AGENT_DT / 2, AGENT_DT), 6)
    idx = np.array([ego.index(tt) for tt in t_grid])
    s_e, d_e = ego.s[idx], ego.d[idx]
    occ = _Occupancy(len(t_grid))
    occ.set_ego(s_e, d_e)
    agents: list[Agent] = []
    notes: dict = {}
    lo_s, hi_s = road.s0 + 1.0, road.s_max - 1.0

    def add(kind, category, s, d, yaw_offset, moving, color=None, force=False):
        size = _size(rng, category)
        w, l, _ = size
        half_l = l / 2 if kind not in ("standing", "static") else max(w, l) / 2
        half_w = w / 2 if kind not in ("standing", "static") else max(w, l) / 2
        s = np.broadcast_to(np.asarray(s, dtype=float), t_grid.shape).copy()
        valid = (s > lo_s) & (s < hi_s)
        box = occ.boxes(s, d, half_l, half_w)
        if not force and not occ.free(box, valid):
            return None
        occ.add(box, valid)
        if color is None:
            color = CAR_COLORS[int(rng.integers(len(CAR_COLORS)))]
        agent = Agent(key=f"{kind}-{len(agents)}", category=category, size=size, kind=kind, s=s,
                      d=np.broadcast_to(np.asarray(d, dtype=float), t_grid.shape).copy(),
                      yaw_offset=yaw_offset, color=color, moving=moving)
        agents.append(agent)
        return agent

    notes.update(_scripted_agents(script, ego, offsets, s_e, add, rng))

    span_t = t_grid
    for kind, share in GROUPS:
        for _ in range(_count(kind, share, density, s_e, span_t, rng)):
            for _attempt in range(8):
                spec = _sample_agent(kind, rng, script)
                if spec is None:
                    continue
                category, d, speed, yaw_offset, moving = spec
                # Spread the agent's initial position over every s0 that brings it near the ego at some time.
                rel = s_e - speed * span_t
                s0 = _u(rng, rel.min() - ANNOTATION_RANGE_M, rel.max() + ANNOTATION_RANGE_M)
                s = s0 + speed * span_t
                if add(kind, category, s, d, yaw_offset, moving, color=_agent_color(kind, category, rng)) is not None:
                    break
    return agents, notes


def _group_speed(kind: str) -> float:
    return {"traffic": 9.0, "oncoming": -10.0, "walking": 0.0, "cyclist": 4.5}.get(kind, 0.0)


def _count(kind: str, share: float, density: int, s_e: np.ndarray, t: np.ndarray, rng) -> int:
    """How many agents of a group give ``share * density`` of them near the ego at any time."""
    if density <= 0:
        return 0
    v = _group_speed(kind)
    if kind == "traffic":
        v = float((s_e[-1] - s_e[0]) / (t[-1] - t[0]))
    rel = s_e - v * t
    extent = float(rel.max() - rel.min()) + 2 * ANNOTATION_RANGE_M
    # Lateral offsets and the round ego range make a 100 m window of road hold a bit less than the 50 m disc.
    expected = share * density * extent / (2 * ANNOTATION_RANGE_M) * 1.25
    base = int(expected)
    return base + int(rng.random() < expected - base)


def _sample_agent(kind: str, rng, script: Script):
    """(category, d, ds/dt, yaw offset, moving) of one agent of a group, or None for an offset refused."""
    if kind == "parked":
        category = "vehicle.car" if rng.random() < 0.88 else "vehicle.truck"
        d, speed, yaw_offset, moving = road_mod.PARKING_D, 0.0, (math.pi if rng.random() < 0.15 else 0.0), False
    elif kind == "traffic":
        category = _choice(rng, VEHICLE_MIX)
        d = road_mod.LANES_SAME[int(rng.integers(3))]
        speed = float(np.clip(script.v0 if script.v0 > 2 else 8.0, 4.0, 13.0) + rng.normal(0, 1.5))
        yaw_offset, moving = 0.0, True
    elif kind == "oncoming":
        category = _choice(rng, VEHICLE_MIX)
        d = road_mod.LANES_ONCOMING[int(rng.integers(2))]
        speed = -_u(rng, 7.0, 13.0)
        yaw_offset, moving = math.pi, True
    elif kind in ("walking", "standing"):
        category = "human.pedestrian.adult" if rng.random() < 0.9 else "human.pedestrian.child"
        side = road_mod.SIDEWALK_RIGHT if rng.random() < 0.55 else road_mod.SIDEWALK_LEFT
        d = _u(rng, side[0] + 0.5, side[1] - 0.5)
        if kind == "walking":
            speed = _u(rng, 0.9, 1.6) * (1 if rng.random() < 0.5 else -1)
            yaw_offset, moving = (0.0 if speed > 0 else math.pi), True
        else:
            speed, yaw_offset, moving = 0.0, _u(rng, -math.pi, math.pi), False
    elif kind == "cyclist":
        category, d, speed, yaw_offset, moving = "vehicle.bicycle", road_mod.BIKE_D, _u(rng, 3.0, 6.0), 0.0, True
    else:  # static objects at the kerb
        r = rng.random()
        if r < 0.6:
            category, d = "movable_object.trafficcone", _u(rng, -8.1, -7.9)
        elif r < 0.8:
            category, d = "movable_object.barrier", _u(rng, 12.6, 13.0)
        else:
            category, d = "vehicle.bicycle", _u(rng, -10.8, -10.4)
        speed, yaw_offset, moving = 0.0, 0.0, False
    if not _offset_ok(d, script):
        return None
    return category, d, speed, yaw_offset, moving


def make_drive(name: str, template_index: int, seed: int):
    """The script, road and ego of a scene: the first draws of its random stream, which is returned too
    (the map of a set written earlier is rebuilt from these alone)."""
    number = int(name[-4:])
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), number, template_index]))
    template = TEMPLATES[template_index % len(TEMPLATES)]
    script = template(rng)
    road, ego, phases, offsets = simulate_ego(script, rng)
    return rng, script, road, ego, phases, offsets


def make_scene(name: str, template_index: int, seed: int, density: int) -> Scene:
    rng, script, road, ego, phases, offsets = make_drive(name, template_index, seed)
    agents, notes = place_agents(script, road, ego, offsets, density, rng)
    return Scene(name=name, template=script.template, road=road, ego=ego, agents=agents, phases=phases,
                 script=script, offsets=offsets, notes=notes)
