"""A small online tracker over the keyframes of one scene: recovers 2 s histories for detections.

Per keyframe (in time order) the live tracks are predicted to the keyframe's time with their last detected
velocity (constant velocity, global frame) and assigned to the detections by Hungarian matching
(``scipy.optimize.linear_sum_assignment``) on xy centre distance. A pair is allowed only when the classes
agree and the distance is within the class gate, which scales with the time since the track was last seen
(``gate_m[cls] * max(dt, 0.5 s) / 0.5 s``). Unmatched detections start new tracks; a track unseen for more
than ``max_age_s`` ends. Causal (a frame only uses earlier frames) and deterministic (detections are
sorted before matching, track ids count up in order of birth).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from llavida_core.detections import DETECTION_NAMES, Detection

# Gates (m per 0.5 s) for the centre distance after velocity prediction: CenterPoint's nuScenes tracking
# values (NUSCENE_CLS_VELOCITY_ERROR: car 4, truck 4, bus 5.5, trailer 3, pedestrian 1, motorcycle 13,
# bicycle 3), made for lidar-grade errors, raised to at least GATE_FLOOR_M because a camera detector's
# centre error is about twice a lidar detector's (docs/design.md "BEVFormer provider" has the measurement).
CENTERPOINT_GATES_M = {"car": 4.0, "truck": 4.0, "bus": 5.5, "trailer": 3.0, "pedestrian": 1.0,
                       "motorcycle": 13.0, "bicycle": 3.0}
GATE_FLOOR_M = 3.0
DEFAULT_GATES_M = {name: max(CENTERPOINT_GATES_M.get(name, 0.0), GATE_FLOOR_M) for name in DETECTION_NAMES}
DEFAULT_MAX_AGE_S = 1.0  # a track survives two missed keyframes (2 Hz)
KEYFRAME_DT_S = 0.5
_INFEASIBLE = 1e9


@dataclass
class Frame:
    """One keyframe of a scene as the tracker sees it."""

    sample_token: str
    time_s: float
    detections: list[Detection]


@dataclass
class Track:
    track_id: str
    cls: str
    times_s: list[float] = field(default_factory=list)
    detections: list[Detection] = field(default_factory=list)

    def observation_near(self, time_s: float, tolerance_s: float) -> Detection | None:
        """The detection of this track closest to ``time_s`` within ``tolerance_s`` (earlier on ties)."""
        best, best_dt = None, float("inf")
        for t, det in zip(self.times_s, self.detections):  # times ascending: strict < keeps the earlier
            dt = abs(t - time_s)
            if dt <= tolerance_s + 1e-9 and dt < best_dt - 1e-9:
                best, best_dt = det, dt
        return best


@dataclass
class SceneTracks:
    tracks: dict[str, Track]
    by_sample: dict[str, list[tuple[str, Detection]]]  # sample token -> [(track id, detection)]


def _sort_key(det: Detection):
    x, y, _ = det.translation_global
    return (-det.detection_score, det.detection_name, x, y)


def track_scene(frames: list[Frame], *, id_prefix: str = "", gates_m: dict[str, float] | None = None,
                max_age_s: float = DEFAULT_MAX_AGE_S) -> SceneTracks:
    """Track the detections of one scene; ``frames`` in time order. Track ids are ``f"{id_prefix}{n:04d}"``."""
    gates_m = {**DEFAULT_GATES_M, **(gates_m or {})}
    tracks: dict[str, Track] = {}
    by_sample: dict[str, list[tuple[str, Detection]]] = {}
    live: list[Track] = []
    for frame in frames:
        dets = sorted(frame.detections, key=_sort_key)
        live = [tr for tr in live if frame.time_s - tr.times_s[-1] <= max_age_s + 1e-6]
        assigned: list[str | None] = [None] * len(dets)
        if live and dets:
            cost = np.full((len(live), len(dets)), _INFEASIBLE)
            det_xy = np.array([d.translation_global[:2] for d in dets])
            det_cls = [d.detection_name for d in dets]
            for i, tr in enumerate(live):
                last = tr.detections[-1]
                dt = frame.time_s - tr.times_s[-1]
                pred = np.asarray(last.translation_global[:2]) + dt * np.asarray(last.velocity_global)
                dist = np.linalg.norm(det_xy - pred, axis=1)
                gate = gates_m[tr.cls] * max(dt, KEYFRAME_DT_S) / KEYFRAME_DT_S
                ok = (dist <= gate) & np.array([c == tr.cls for c in det_cls])
                cost[i, ok] = dist[ok]
            # Infeasible pairs cost more than any sum of feasible ones: the assignment maximises the number
            # of feasible matches, then minimises their total distance; infeasible pairs are dropped after.
            rows, cols = _assign(cost)
            for i, j in zip(rows, cols):
                if cost[i, j] < _INFEASIBLE:
                    assigned[j] = live[i].track_id
        for j, det in enumerate(dets):
            if assigned[j] is None:
                tr = Track(track_id=f"{id_prefix}{len(tracks):04d}", cls=det.detection_name)
                tracks[tr.track_id] = tr
                live.append(tr)
                assigned[j] = tr.track_id
            tr = tracks[assigned[j]]
            tr.times_s.append(frame.time_s)
            tr.detections.append(det)
        by_sample[frame.sample_token] = list(zip(assigned, dets))
    return SceneTracks(tracks=tracks, by_sample=by_sample)


def _assign(cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from scipy.optimize import linear_sum_assignment  # import here: plugin modules import light

    return linear_sum_assignment(cost)
