"""The model-based meta-action labeler (``model``, paper appendix A.1): a small Transformer classifier over each
1-s interval's ego kinematics, trained on expert labels by ``llavida labeler train``
(:mod:`llavida_core.data.labeler_train`) and chosen by ``data.options.labeler: {name: model, options: {path: DIR}}``.

``DIR`` holds ``model.safetensors`` (the weights), ``config.json`` (format, architecture, label sets, features,
the weights' sha256, how it was trained) and ``accuracy.json`` (held-out accuracy, written by the training).
Imports stay light: torch is imported when a configured labeler first labels.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from llavida_core.data.expert import EXPERT_LATERAL, EXPERT_LONGITUDINAL
from llavida_core.errors import UserError
from llavida_core.io import read_json
from llavida_core.labeler import (
    N_INTERVALS,
    STEPS_PER_INTERVAL,
    WINDOW_KEYFRAMES,
    EgoWindow,
    MetaActionLabeler,
    MetaActions,
    cumulative_from_intervals,
    fill_unobserved,
)

FORMAT = "llavida-meta-action-labeler"
FORMAT_VERSION = 1
WEIGHTS_FILE, CONFIG_FILE, ACCURACY_FILE = "model.safetensors", "config.json", "accuracy.json"
# One token per keyframe of the window, relative to the interval's start keyframe a (scaled to about unit size).
FEATURES = ("dt_s", "forward_10m", "left_10m", "dyaw_rad", "speed_10mps", "dv_mps", "yaw_rate_radps",
            "in_interval")
KEYFRAME_DT_S = 0.5


class Architecture(BaseModel):
    model_config = ConfigDict(extra="forbid")

    d_model: int = Field(32, ge=4, le=512)
    heads: int = Field(4, ge=1, le=16)
    layers: int = Field(2, ge=1, le=8)
    ff: int = Field(64, ge=4, le=2048)


class ModelLabelerOptions(BaseModel):
    """``data.options.labeler.options`` of the ``model`` labeler."""

    model_config = ConfigDict(extra="forbid")

    path: str = Field(..., min_length=1, max_length=4096)  # a folder `llavida labeler train` wrote


def interval_features(windows: list[EgoWindow]) -> tuple[np.ndarray, np.ndarray]:
    """(N * 3, 7, len(FEATURES)) float32 token features and (N * 3, 7) bool ``missing``, window-major: row
    ``3 i + k`` is interval k of window i."""
    n = len(windows)
    yaw = np.array([w.yaw_global for w in windows], dtype=np.float64).reshape(n, WINDOW_KEYFRAMES)
    speed = np.array([w.speed for w in windows], dtype=np.float64).reshape(n, WINDOW_KEYFRAMES)
    rate = np.array([w.yaw_rate for w in windows], dtype=np.float64).reshape(n, WINDOW_KEYFRAMES)
    pos = np.array([w.pos_global for w in windows], dtype=np.float64).reshape(n, WINDOW_KEYFRAMES, 2)
    valid = np.arange(WINDOW_KEYFRAMES)[None, :] < np.array([w.n_valid for w in windows]).reshape(n, 1)
    j = np.arange(WINDOW_KEYFRAMES)[None, :]
    out = np.zeros((n, N_INTERVALS, WINDOW_KEYFRAMES, len(FEATURES)), dtype=np.float32)
    for k in range(N_INTERVALS):
        a = k * STEPS_PER_INTERVAL
        d = pos - pos[:, a:a + 1]
        c, s = np.cos(yaw[:, a:a + 1]), np.sin(yaw[:, a:a + 1])
        inside = (j >= a) & (j <= a + STEPS_PER_INTERVAL)
        feats = (np.broadcast_to((j - a) * KEYFRAME_DT_S, yaw.shape), (d[..., 0] * c + d[..., 1] * s) / 10.0,
                 (-d[..., 0] * s + d[..., 1] * c) / 10.0, (yaw - yaw[:, a:a + 1] + math.pi) % (2 * math.pi) - math.pi,
                 speed / 10.0, speed - speed[:, a:a + 1], rate, np.broadcast_to(inside, yaw.shape))
        out[:, k] = np.stack(feats, axis=-1) * valid[..., None]
    missing = np.repeat(~valid[:, None, :], N_INTERVALS, axis=1)
    return out.reshape(n * N_INTERVALS, WINDOW_KEYFRAMES, len(FEATURES)), missing.reshape(n * N_INTERVALS, -1)


def file_sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _expect(ok: bool, where: Path, what: str) -> None:
    if not ok:
        raise UserError(f"{where}: {what} (not a labeler `llavida labeler train` wrote, or another version of it)")


def read_saved(path: Path) -> dict:
    """The checked ``config.json`` of a saved labeler (its weights' sha256 verified); one line on anything
    missing or garbled."""
    if not path.is_dir():
        raise UserError(f"labeler model folder not found: {path} (make one with `llavida labeler train`)")
    where = path / CONFIG_FILE
    config = read_json(where, "labeler model config")
    _expect(isinstance(config, dict) and config.get("format") == FORMAT, where, f"format is not {FORMAT!r}")
    _expect(config.get("format_version") == FORMAT_VERSION, where, f"format_version is not {FORMAT_VERSION}")
    for key, want in (("lateral_labels", EXPERT_LATERAL), ("longitudinal_labels", EXPERT_LONGITUDINAL),
                      ("features", FEATURES)):
        _expect(config.get(key) == list(want), where, f"{key} are not {', '.join(want)}")
    try:
        Architecture.model_validate(config.get("architecture"))
    except ValidationError as err:
        _expect(False, where, f"architecture: {err.errors()[0]['msg']}")
    weights = path / WEIGHTS_FILE
    if not weights.is_file():
        raise UserError(f"labeler model weights not found: {weights}")
    digest = file_sha256(weights)
    if digest != config.get("weights_sha256"):
        raise UserError(f"{weights}: sha256 {digest[:12]}… is not the weights_sha256 of {where} (a weights file of "
                        f"another training, or a damaged one)")
    return {**config, "path": str(path.resolve())}


def load_net(path: Path, config: dict):
    """The network of a saved labeler, weights loaded strictly (a file of other shapes: one line)."""
    from safetensors.torch import load_file

    from llavida_core.backbones.loading import check_safetensors
    from llavida_core.data.labeler_net import make_net

    weights = path / WEIGHTS_FILE
    check_safetensors(weights)
    net = make_net(config["architecture"], len(FEATURES), len(EXPERT_LATERAL), len(EXPERT_LONGITUDINAL))
    try:
        net.load_state_dict(load_file(str(weights)), strict=True)
    except (RuntimeError, ValueError, OSError) as err:
        raise UserError(f"{weights}: not this labeler's weights ({str(err).splitlines()[0][:200]})") from None
    net.eval()
    return net


def decode(windows: list[EgoWindow], lat_idx, lon_idx) -> list[MetaActions]:
    """Class indices (N * 3 rows, window-major) as each window's MetaActions: unobserved intervals filled as the
    rule labeler fills them, cumulative labels composed from the intervals."""
    out = []
    for i, w in enumerate(windows):
        per = [[EXPERT_LATERAL[int(lat_idx[N_INTERVALS * i + k])], EXPERT_LONGITUDINAL[int(lon_idx[N_INTERVALS * i + k])]]
               for k in range(N_INTERVALS)]
        per = fill_unobserved(per, w)
        out.append(MetaActions(per, cumulative_from_intervals(per), w.mask()))
    return out


class ModelLabeler(MetaActionLabeler):
    """The model-based labeler: the classifier saved in ``options.path`` labels each 1-s interval."""

    name = "model"
    options = ModelLabelerOptions
    _saved: dict | None = None
    _net = None

    def configure(self, settings):
        bound = super().configure(settings)
        bound._saved = read_saved(Path(settings.path).expanduser())  # checked before the build writes anything
        bound._net = None
        return bound

    def _network(self):
        if self._saved is None:
            raise UserError("labeler 'model' needs options.path (a folder `llavida labeler train` wrote)")
        if self._net is None:
            self._net = load_net(Path(self._saved["path"]), self._saved)
        return self._net

    def label(self, window: EgoWindow) -> MetaActions:
        return self.label_many([window])[0]

    def label_many(self, windows: list[EgoWindow]) -> list[MetaActions]:
        from llavida_core.data.labeler_net import predict

        x, missing = interval_features(windows)
        lat, lon = predict(self._network(), x, missing)
        return decode(windows, lat, lon)

    def describe(self) -> dict:
        saved = self._saved or {}
        return {"name": self.name, "options": {"path": saved.get("path")},
                "weights_sha256": saved.get("weights_sha256"), "trained": saved.get("trained")}
