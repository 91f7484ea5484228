"""The ``bevformer`` perception provider: objects of a keyframe from a nuScenes detection-submission file.

Detections (global frame) above ``score_threshold`` are tracked over the keyframes of their scene
(:mod:`.tracker`); each object of the current keyframe gets its position, yaw and velocity in the current
BEV frame (docs/metrics.md "The frame") and the history of its track at -2.0 ... -0.5 s, also in the current
frame, with a mask for steps where the track was not detected. Detected objects carry no future.

Context: ``objects(context, sample_token)`` takes the builder's ``PerceptionContext`` (its
``reader.nusc``), a ``NuScenesReader`` (``.nusc``) or a devkit ``NuScenes`` itself; only
``nusc.get(table, token)`` and ``nusc.sample`` are used, and the BEV frame is computed here from the
keyframe's LIDAR_TOP sample_data.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Annotated, Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from llavida_core.detections import (
    DEFAULT_SCORE_THRESHOLD,
    DETECTION_NAME_TO_CATEGORY,
    DETECTION_NAMES,
    Submission,
    check_tokens,
    load_submission,
    sample_global2bev,
    scene_sample_tokens,
)
from llavida_core.errors import UserError
from llavida_core.geometry import Rigid, box_yaw_global_to_bev, points_global_to_bev, vectors_global_to_bev
from llavida_core.perception import ObjectState, PerceptionProvider

from .tracker import DEFAULT_GATES_M, DEFAULT_MAX_AGE_S, Frame, SceneTracks, track_scene

HISTORY_OFFSETS_S = (2.0, 1.5, 1.0, 0.5)  # history steps before the current keyframe


class BEVFormerOptions(BaseModel):
    """Options of the ``bevformer`` provider (``--detections`` on the CLI sets ``detections``)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    detections: Path | None = Field(None, description="nuScenes detection-submission JSON (results_nusc.json)")
    score_threshold: float = Field(DEFAULT_SCORE_THRESHOLD, ge=0.0, le=1.0,
                                   description="keep detections with detection_score >= this")
    allow_missing: bool = Field(False, description="a sample missing from the file has no objects (counted) "
                                                   "instead of being an error")
    max_age_s: float = Field(DEFAULT_MAX_AGE_S, ge=0.0, le=60.0, description="a track ends after this long unseen")
    gates_m: dict[str, Annotated[float, Field(gt=0.0, le=1000.0)]] = Field(
        default_factory=lambda: dict(DEFAULT_GATES_M), description="per-class matching gate (m per 0.5 s)")
    history_tolerance_s: float = Field(0.25, gt=0.0, le=10.0, description="a track observation counts for a history "
                                                                  "step within this time of it")

    @field_validator("gates_m")
    @classmethod
    def _known_classes(cls, gates: dict[str, float]) -> dict[str, float]:
        for name, gate in gates.items():
            if name not in DETECTION_NAMES:
                raise ValueError(f"unknown class {name!r}; known: {', '.join(DETECTION_NAMES)}")
            if not gate > 0:
                raise ValueError(f"gate of {name!r} must be > 0, got {gate}")
        return gates


def _nusc_of(context: Any):
    """The devkit handle of a context: the builder's PerceptionContext (``.reader.nusc``), a reader
    (``.nusc``), or a ``NuScenes`` itself."""
    reader = getattr(context, "reader", None)
    if reader is not None and hasattr(reader, "nusc"):
        return reader.nusc
    return getattr(context, "nusc", context)


class BEVFormerProvider(PerceptionProvider):
    name: ClassVar[str] = "bevformer"
    provides_future: ClassVar[bool] = False
    options = BEVFormerOptions

    def __init__(self, settings: BEVFormerOptions | None = None) -> None:
        self.settings = settings or BEVFormerOptions()
        self._submission: Submission | None = None
        self._checked_nusc: int | None = None
        self._scenes: dict[str, tuple[SceneTracks, list[str]]] = {}  # scene -> (tracks, missing tokens)
        self.missing_tokens: set[str] = set()  # samples asked for that the file lacks (allow_missing)

    # ------------------------------------------------------------ configuration
    def configure(self, settings: BEVFormerOptions) -> BEVFormerProvider:
        """A fresh provider with ``settings``: its own caches, none shared with the registered one."""
        return BEVFormerProvider(settings)

    def with_source(self, source: str) -> BEVFormerProvider:
        """``--perception bevformer:FILE``: this provider reading ``FILE`` (``perception_options`` go on top)."""
        return self.configure(self.parse_options({"detections": source}))

    @property
    def source(self) -> str:
        """What dataset metadata records as ``options.perception``: ``bevformer:<absolute file>``."""
        return f"bevformer:{self._path()}"

    def describe(self) -> dict:
        """Provenance for dataset metadata: file, its sha256, the options, and the samples it lacked."""
        path = self._path()
        return {
            "provider": self.name,
            "detections": str(path),
            "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
            "score_threshold": self.settings.score_threshold,
            "allow_missing": self.settings.allow_missing,
            "max_age_s": self.settings.max_age_s,
            "missing_samples": sorted(self.missing_tokens),
        }

    def _path(self) -> Path:
        if self.settings.detections is None:
            raise UserError("perception bevformer needs a detections file (--detections results_nusc.json)")
        return Path(self.settings.detections).resolve()

    def submission(self) -> Submission:
        if self._submission is None:
            self._submission = load_submission(self._path())
        return self._submission

    # ------------------------------------------------------------ objects
    def objects(self, context: Any, sample_token: str) -> list[ObjectState]:
        nusc = _nusc_of(context)
        sub = self.submission()
        if self._checked_nusc != id(nusc):
            check_tokens(sub, (s["token"] for s in nusc.sample))
            self._checked_nusc = id(nusc)
        sample = nusc.get("sample", sample_token)
        tracks, missing = self._scene(nusc, sample["scene_token"])
        if missing and not self.settings.allow_missing:
            scene_name = nusc.get("scene", sample["scene_token"])["name"]
            raise UserError(f"{sub.path}: sample {missing[0]!r} (scene {scene_name}) is missing from the "
                            f"detections file; allow missing samples (--allow-missing) to give them no objects")
        if sample_token in missing:
            self.missing_tokens.add(sample_token)
            return []
        g2b = sample_global2bev(nusc, sample_token)
        now_s = sample["timestamp"] / 1e6
        out = []
        for track_id, det in tracks.by_sample[sample_token]:
            out.append(self._object_state(track_id, det, tracks, g2b, now_s))
        return out

    def _scene(self, nusc, scene_token: str) -> tuple[SceneTracks, list[str]]:
        if scene_token not in self._scenes:
            sub, opts = self.submission(), self.settings
            frames, missing = [], []
            for token in scene_sample_tokens(nusc, scene_token):
                if token not in sub:
                    missing.append(token)  # tracked as a keyframe without detections
                frames.append(Frame(token, nusc.get("sample", token)["timestamp"] / 1e6,
                                    sub.detections(token, opts.score_threshold)))
            scene_name = nusc.get("scene", scene_token)["name"]
            tracks = track_scene(frames, id_prefix=f"{scene_name}/", gates_m=opts.gates_m,
                                 max_age_s=opts.max_age_s)
            self._scenes[scene_token] = (tracks, missing)
        return self._scenes[scene_token]

    def _object_state(self, track_id, det, tracks: SceneTracks, g2b: Rigid, now_s: float) -> ObjectState:
        track = tracks.tracks[track_id]
        history_global = np.zeros((len(HISTORY_OFFSETS_S), 3))
        history_mask = np.zeros(len(HISTORY_OFFSETS_S), dtype=np.float32)
        for k, offset in enumerate(HISTORY_OFFSETS_S):
            past = track.observation_near(now_s - offset, self.settings.history_tolerance_s)
            if past is not None:
                history_global[k] = past.translation_global
                history_mask[k] = 1.0
        history_bev = np.where(history_mask[:, None] > 0, points_global_to_bev(history_global, g2b), 0.0)
        vx, vy = det.velocity_global
        return ObjectState(
            track_id=track_id,
            category=DETECTION_NAME_TO_CATEGORY[det.detection_name],
            cls=det.detection_name,
            position_bev=points_global_to_bev(np.asarray(det.translation_global), g2b),
            velocity_bev=vectors_global_to_bev(np.array([vx, vy, 0.0]), g2b),
            yaw_bev=float(box_yaw_global_to_bev(np.asarray(det.rotation_global), g2b)),
            size_wlh=np.asarray(det.size_wlh, dtype=np.float64),
            history_bev=history_bev,
            history_mask=history_mask,
            future_bev=None,
            future_mask=None,
            score=det.detection_score,
        )
