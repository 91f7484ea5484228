"""The nuScenes detection-submission format (``results_nusc.json``), read with errors that name the field.

Any camera or lidar detector that writes the standard submission file (BEVFormer, BEVDet, CenterPoint, ...)
can feed the ``bevformer`` perception provider or a sibling plugin through :func:`load_submission`. The file
is in the *global* frame::

    {"meta": {...}, "results": {sample_token: [{"sample_token", "translation": [x, y, z],
        "size": [w, l, h], "rotation": [w, x, y, z], "velocity": [vx, vy], "detection_name",
        "detection_score", "attribute_name"}, ...]}}

Also here: the ten detection classes (the prompt classes), their mapping from / to nuScenes categories,
and the checks behind ``llavida perception check`` (coverage, score histogram, precision / recall at 2 m).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from llavida_core.errors import UserError
from llavida_core.guard import check_text

# The nuScenes detection classes; they are also the short classes the prompts print.
DETECTION_NAMES = ("car", "truck", "bus", "trailer", "construction_vehicle", "pedestrian", "motorcycle",
                   "bicycle", "traffic_cone", "barrier")

# nuScenes category -> detection class (the devkit's nuscenes.eval.detection.utils table).
CATEGORY_TO_DETECTION_NAME = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}

# Detection class -> the nuScenes category an ObjectState of a detection carries. A detector cannot tell a
# rigid from a bendy bus or an adult from a child: we take the most frequent category of each class.
DETECTION_NAME_TO_CATEGORY = {
    "car": "vehicle.car",
    "truck": "vehicle.truck",
    "bus": "vehicle.bus.rigid",
    "trailer": "vehicle.trailer",
    "construction_vehicle": "vehicle.construction",
    "pedestrian": "human.pedestrian.adult",
    "motorcycle": "vehicle.motorcycle",
    "bicycle": "vehicle.bicycle",
    "traffic_cone": "movable_object.trafficcone",
    "barrier": "movable_object.barrier",
}

MATCH_RADIUS_M = 2.0  # centre distance (xy) of a true positive in `perception check`
DEFAULT_SCORE_THRESHOLD = 0.3  # detections kept by the bevformer provider (our choice, docs/design.md)
SCORE_BINS = tuple(round(0.1 * i, 1) for i in range(11))  # 0.0, 0.1, ..., 1.0


def scene_sample_tokens(nusc, scene_token: str) -> list[str]:
    """Keyframe tokens of a scene in time order (devkit ``NuScenes`` or anything with its ``get``)."""
    tokens, token = [], nusc.get("scene", scene_token)["first_sample_token"]
    while token:
        tokens.append(token)
        token = nusc.get("sample", token)["next"]
    return tokens


def sample_global2bev(nusc, sample_token: str):
    """Global -> BEV frame of a keyframe: inverse of ego_pose ∘ calibrated_sensor of its LIDAR_TOP data."""
    from llavida_core.geometry import global2bev

    sample = nusc.get("sample", sample_token)
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    return global2bev(nusc.get("ego_pose", sd["ego_pose_token"]),
                      nusc.get("calibrated_sensor", sd["calibrated_sensor_token"]))


def category_to_detection_name(category: str) -> str | None:
    """The detection class of a nuScenes category, ``None`` for categories outside the ten classes."""
    return CATEGORY_TO_DETECTION_NAME.get(category)


@dataclass(frozen=True)
class Detection:
    """One detected box, global frame (nuScenes conventions: size w, l, h; rotation quaternion w, x, y, z)."""

    sample_token: str
    translation_global: tuple[float, float, float]
    size_wlh: tuple[float, float, float]
    rotation_global: tuple[float, float, float, float]
    velocity_global: tuple[float, float]  # NaN in the file (allowed by the format) is read as 0.0
    detection_name: str
    detection_score: float
    attribute_name: str = ""


@dataclass
class Submission:
    path: Path
    meta: dict
    results: dict[str, list[Detection]]

    def __contains__(self, sample_token: str) -> bool:
        return sample_token in self.results

    def detections(self, sample_token: str, min_score: float = 0.0) -> list[Detection]:
        return [d for d in self.results.get(sample_token, []) if d.detection_score >= min_score]

    def scores(self) -> np.ndarray:
        return np.array([d.detection_score for dets in self.results.values() for d in dets], dtype=np.float64)


def _numbers(value, n: int, where: str, *, allow_nan: bool = False) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise UserError(f"{where}: expected a list of {n} numbers, got {json.dumps(value)[:60]}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise UserError(f"{where}: expected numbers, got {json.dumps(value)[:60]}")
        v = float(v)
        if not math.isfinite(v):
            if not (allow_nan and math.isnan(v)):
                raise UserError(f"{where}: numbers must be finite, got {value}")
            v = 0.0
        out.append(v)
    return tuple(out)


def parse_detection(obj, where: str, sample_token: str) -> Detection:
    """One entry of ``results[sample_token]``; ``where`` prefixes every error (file and position)."""
    if not isinstance(obj, dict):
        raise UserError(f"{where}: a detection must be an object, got {type(obj).__name__}")
    for key in ("translation", "size", "rotation", "velocity", "detection_name", "detection_score"):
        if key not in obj:
            raise UserError(f"{where}: missing field {key!r}")
    name = obj["detection_name"]
    if name not in DETECTION_NAMES:
        raise UserError(f"{where}.detection_name: unknown class {name!r}; known: {', '.join(DETECTION_NAMES)}")
    score = obj["detection_score"]
    if isinstance(score, bool) or not isinstance(score, (int, float)) or not math.isfinite(score):
        raise UserError(f"{where}.detection_score: expected a finite number, got {score!r}")
    token = obj.get("sample_token", sample_token)
    if token != sample_token:
        raise UserError(f"{where}.sample_token: {token!r} is listed under sample {sample_token!r}")
    rotation = _numbers(obj["rotation"], 4, f"{where}.rotation")
    if not math.isclose(sum(q * q for q in rotation), 1.0, rel_tol=0.0, abs_tol=1e-3):
        raise UserError(f"{where}.rotation: not a unit quaternion (w, x, y, z): {list(rotation)}")
    attribute = obj.get("attribute_name", "")
    if not isinstance(attribute, str):
        raise UserError(f"{where}.attribute_name: expected a string, got {attribute!r}")
    check_text(attribute, f"{where}.attribute_name")  # the one rule for text from a provider (llavida_core/guard.py)
    return Detection(
        sample_token=sample_token,
        translation_global=_numbers(obj["translation"], 3, f"{where}.translation"),
        size_wlh=_numbers(obj["size"], 3, f"{where}.size"),
        rotation_global=rotation,
        velocity_global=_numbers(obj["velocity"], 2, f"{where}.velocity", allow_nan=True),
        detection_name=name,
        detection_score=float(score),
        attribute_name=attribute,
    )


def parse_submission(data, path: Path | str) -> Submission:
    """Validate a loaded submission object; errors name the file and the field."""
    path = Path(path)
    if not isinstance(data, dict):
        raise UserError(f"{path}: a detection submission must be a JSON object with 'meta' and 'results'")
    for key in ("meta", "results"):
        if key not in data:
            raise UserError(f"{path}: missing top-level field {key!r}")
    if not isinstance(data["meta"], dict):
        raise UserError(f"{path}: field 'meta' must be an object")
    if not isinstance(data["results"], dict):
        raise UserError(f"{path}: field 'results' must be an object (sample_token -> list of detections)")
    results: dict[str, list[Detection]] = {}
    for token, dets in data["results"].items():
        if not isinstance(dets, list):
            raise UserError(f"{path}: results[{token!r}] must be a list of detections")
        results[token] = [parse_detection(d, f"{path}: results[{token!r}][{i}]", token)
                          for i, d in enumerate(dets)]
    return Submission(path=path, meta=dict(data["meta"]), results=results)


def load_submission(path: Path | str) -> Submission:
    """Read and validate ``results_nusc.json``. Missing file, bad JSON or a bad field -> UserError."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"detections file not found: {path}")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise UserError(f"{path}: not valid JSON ({err.msg} at line {err.lineno})") from None
    except UnicodeDecodeError:
        raise UserError(f"{path}: not a UTF-8 text file") from None
    except RecursionError:  # the decoder recurses per level: [[[...]]] 10**6 deep was a traceback
        raise UserError(f"{path}: not valid JSON (nested too deeply)") from None
    return parse_submission(data, path)


def detection_to_json(det: Detection) -> dict:
    """The submission-file form of a detection (inverse of :func:`parse_detection`)."""
    return {
        "sample_token": det.sample_token,
        "translation": [float(v) for v in det.translation_global],
        "size": [float(v) for v in det.size_wlh],
        "rotation": [float(v) for v in det.rotation_global],
        "velocity": [float(v) for v in det.velocity_global],
        "detection_name": det.detection_name,
        "detection_score": float(det.detection_score),
        "attribute_name": det.attribute_name,
    }


def submission_to_json(results: Mapping[str, Iterable[Detection]], meta: dict | None = None) -> dict:
    meta = meta if meta is not None else {"use_camera": True, "use_lidar": False, "use_radar": False,
                                          "use_map": False, "use_external": False}
    return {"meta": meta, "results": {tok: [detection_to_json(d) for d in dets] for tok, dets in results.items()}}


def check_tokens(submission: Submission, known_tokens: Iterable[str]) -> None:
    """Every sample token of the file must exist in the dataset (a file for another version is an error)."""
    known = set(known_tokens)
    for token in submission.results:
        if token not in known:
            raise UserError(f"{submission.path}: sample token {token!r} is not in the dataset")


def missing_samples(submission: Submission, sample_tokens: Iterable[str]) -> list[str]:
    """Tokens of the split that the file does not list (in the given order)."""
    return [t for t in sample_tokens if t not in submission.results]


def score_histogram(scores: np.ndarray) -> dict[str, int]:
    """Counts per 0.1-wide score bin, keyed "0.0-0.1" ... "0.9-1.0" (1.0 falls in the last bin)."""
    counts, _ = np.histogram(np.clip(scores, 0.0, 1.0), bins=np.asarray(SCORE_BINS))
    return {f"{lo:.1f}-{hi:.1f}": int(c) for lo, hi, c in zip(SCORE_BINS[:-1], SCORE_BINS[1:], counts)}


def match_counts(det_xy: np.ndarray, det_cls: list[str], det_score: np.ndarray, gt_xy: np.ndarray,
                 gt_cls: list[str], radius_m: float = MATCH_RADIUS_M) -> int:
    """True positives of one sample: nuScenes-style greedy matching, highest score first, same class,
    nearest unmatched GT centre within ``radius_m`` (xy, metres)."""
    if len(det_xy) == 0 or len(gt_xy) == 0:
        return 0
    taken = np.zeros(len(gt_xy), dtype=bool)
    gt_cls_arr = np.asarray(gt_cls)
    tp = 0
    # Stable sort on -score: ties keep file order, so the count is deterministic.
    for i in np.argsort(-det_score, kind="stable"):
        dist = np.linalg.norm(gt_xy - det_xy[i], axis=1)
        dist[taken | (gt_cls_arr != det_cls[i])] = np.inf
        j = int(np.argmin(dist))
        if dist[j] <= radius_m:
            taken[j] = True
            tp += 1
    return tp


def precision_recall(submission: Submission, gt_boxes: Mapping[str, list[tuple[np.ndarray, str]]],
                     sample_tokens: Iterable[str], *, min_score: float = 0.0,
                     radius_m: float = MATCH_RADIUS_M) -> dict:
    """Precision / recall over ``sample_tokens`` that the file covers. ``gt_boxes``: token -> [(xy_global,
    detection class)]. Samples missing from the file are left out of both counts (coverage is reported apart)."""
    tp = n_det = n_gt = 0
    for token in sample_tokens:
        if token not in submission.results:
            continue
        dets = submission.detections(token, min_score)
        gts = gt_boxes.get(token, [])
        det_xy = np.array([d.translation_global[:2] for d in dets], dtype=np.float64).reshape(-1, 2)
        gt_xy = np.array([g[0][:2] for g in gts], dtype=np.float64).reshape(-1, 2)
        tp += match_counts(det_xy, [d.detection_name for d in dets],
                           np.array([d.detection_score for d in dets]), gt_xy, [g[1] for g in gts], radius_m)
        n_det += len(dets)
        n_gt += len(gts)
    return {"true_positives": tp, "detections": n_det, "gt_objects": n_gt,
            "precision": tp / n_det if n_det else None, "recall": tp / n_gt if n_gt else None}
