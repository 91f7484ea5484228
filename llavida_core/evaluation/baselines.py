"""Non-VLM baselines that every report can show beside a model (AD-MLP's lesson: ego state alone is strong).

- ``constant-velocity``: repeat the last history displacement (-0.5 s -> now) six times; the BEV origin is
  the current position. Where that history point is masked, drive straight ahead (+y) at the ego speed.
- ``constant-velocity-yaw`` (CTRV): integrate the ego speed and yaw rate, heading 0 along +y, yaw
  counter-clockwise positive (so a left turn moves toward negative x).
- ``ego-mlp``: a small numpy MLP on [speed, acceleration, yaw rate, history (4 x 2) and its mask,
  mission-goal one-hot], trained on the train split in seconds, deterministic for a seed.

All read ``DS/records/<split>/*.jsonl`` (``data/dataset.py`` ``read_records``) and return
``{token: [[x, y]] * 6}``.
"""

from __future__ import annotations

from itertools import pairwise

import numpy as np

from llavida_core.data.dataset import read_records
from llavida_core.errors import UserError

KINDS = ("constant-velocity", "constant-velocity-yaw", "ego-mlp")
STEP_S = 0.5
_TIMES = STEP_S * np.arange(1, 7)


def _field(record: dict, *keys: str):
    value = record
    for key in keys:
        if not isinstance(value, dict) or key not in value:
            token = record.get("sample_token", "?")
            raise UserError(f"record {token}: missing field {'.'.join(keys)}")
        value = value[key]
    return value


def _ego(record: dict, name: str) -> float:
    value = _field(record, "ego", name)
    try:
        return float(value)
    except (TypeError, ValueError):
        raise UserError(f"record {record.get('sample_token', '?')}: ego.{name} is not a number") from None


def constant_velocity(record: dict) -> np.ndarray:
    history = np.asarray(_field(record, "ego_history"), dtype=np.float64).reshape(4, 2)
    mask = np.asarray(record.get("ego_history_mask", [1, 1, 1, 1]), dtype=np.float64).reshape(-1)
    if mask[-1] > 0:
        step = -history[-1]  # displacement over the last 0.5 s (current position is the origin)
    else:
        step = np.array([0.0, _ego(record, "speed_mps") * STEP_S])
    return np.arange(1, 7)[:, None] * step[None, :]


def constant_velocity_yaw(record: dict) -> np.ndarray:
    v, w = _ego(record, "speed_mps"), _ego(record, "yaw_rate_radps")
    if abs(w) < 1e-6:
        return np.stack([np.zeros(6), v * _TIMES], axis=-1)
    theta = w * _TIMES
    return np.stack([v / w * (np.cos(theta) - 1.0), v / w * np.sin(theta)], axis=-1)


def _goal_one_hot(goal) -> list[float]:
    text = str(goal).lower()
    if "left" in text:
        return [1.0, 0.0, 0.0]
    if "right" in text:
        return [0.0, 0.0, 1.0]
    return [0.0, 1.0, 0.0]


def ego_features(record: dict) -> np.ndarray:
    history = np.asarray(_field(record, "ego_history"), dtype=np.float64).reshape(8)
    mask = np.asarray(record.get("ego_history_mask", [1, 1, 1, 1]), dtype=np.float64).reshape(4)
    state = [_ego(record, "speed_mps"), _ego(record, "acceleration_mps2"), _ego(record, "yaw_rate_radps")]
    return np.concatenate([state, history, mask, _goal_one_hot(_field(record, "ego", "mission_goal"))])


class EgoMLP:
    """Two hidden layers (tanh), masked MSE on the 12 future coordinates, Adam on mini-batches of 256
    (so training costs the same few seconds on mini and on trainval), float64."""

    def __init__(self, hidden: int = 64, seed: int = 0):
        self.hidden, self.seed = hidden, seed
        self.params: list[np.ndarray] = []

    def _forward(self, x):
        w1, b1, w2, b2, w3, b3 = self.params
        h1 = np.tanh(x @ w1 + b1)
        h2 = np.tanh(h1 @ w2 + b2)
        return h1, h2, h2 @ w3 + b3

    def fit(self, x: np.ndarray, y: np.ndarray, mask: np.ndarray, steps: int = 1500, lr: float = 3e-3,
            batch: int = 256):
        rng = np.random.default_rng(self.seed)
        self.x_mean, self.x_std = x.mean(0), x.std(0) + 1e-6
        self.y_scale = float(np.abs(y).max()) or 1.0
        xs, ys = (x - self.x_mean) / self.x_std, y / self.y_scale
        sizes = [xs.shape[1], self.hidden, self.hidden, ys.shape[1]]
        self.params = []
        for a, b in pairwise(sizes):
            self.params += [rng.normal(0.0, 1.0 / np.sqrt(a), size=(a, b)), np.zeros(b)]
        m = [np.zeros_like(p) for p in self.params]
        v = [np.zeros_like(p) for p in self.params]
        n = xs.shape[0]
        order = rng.permutation(n)
        for step in range(1, steps + 1):
            rows = order[((step - 1) * batch + np.arange(min(batch, n))) % n]
            xb, yb, mb = xs[rows], ys[rows], mask[rows]
            h1, h2, out = self._forward(xb)
            g_out = 2.0 * mb * (out - yb) / max(float(mb.sum()), 1.0)
            w2, w3 = self.params[2], self.params[4]
            g_h2 = (g_out @ w3.T) * (1.0 - h2**2)
            g_h1 = (g_h2 @ w2.T) * (1.0 - h1**2)
            grads = [xb.T @ g_h1, g_h1.sum(0), h1.T @ g_h2, g_h2.sum(0), h2.T @ g_out, g_out.sum(0)]
            for i, g in enumerate(grads):
                m[i] = 0.9 * m[i] + 0.1 * g
                v[i] = 0.999 * v[i] + 0.001 * g * g
                self.params[i] -= lr * (m[i] / (1 - 0.9**step)) / (np.sqrt(v[i] / (1 - 0.999**step)) + 1e-8)
        return self

    def predict(self, x: np.ndarray) -> np.ndarray:
        return self._forward((x - self.x_mean) / self.x_std)[2] * self.y_scale


def _future(record: dict) -> tuple[np.ndarray, np.ndarray]:
    fut = np.asarray(_field(record, "ego_future"), dtype=np.float64).reshape(12)
    mask = np.asarray(record.get("ego_future_mask", np.ones((6, 2))), dtype=np.float64).reshape(12)
    return fut, mask


def train_ego_mlp(train_records: list[dict], seed: int = 0, steps: int = 1500) -> EgoMLP:
    if not train_records:
        raise UserError("ego-mlp needs training records (the train split is empty)")
    x = np.stack([ego_features(r) for r in train_records])
    fut = [_future(r) for r in train_records]
    y, mask = np.stack([f for f, _ in fut]), np.stack([m for _, m in fut])
    return EgoMLP(seed=seed).fit(x, y, mask, steps=steps)


def _as_output(trajectories: dict[str, np.ndarray]) -> dict[str, list]:
    return {t: [[float(x), float(y)] for x, y in np.asarray(p).reshape(6, 2)] for t, p in trajectories.items()}


def run_baseline(kind: str, dataset, split: str = "val", seed: int = 0, train_split: str = "train") -> dict:
    """Predictions ``{token: [[x, y]] * 6}`` of a baseline on ``split``."""
    if kind not in KINDS:
        raise UserError(f"unknown baseline {kind!r}; known: {', '.join(KINDS)}")
    records = read_records(dataset, split)
    tokens = [str(_field(r, "sample_token")) for r in records]
    if kind == "constant-velocity":
        preds = {t: constant_velocity(r) for t, r in zip(tokens, records)}
    elif kind == "constant-velocity-yaw":
        preds = {t: constant_velocity_yaw(r) for t, r in zip(tokens, records)}
    else:
        model = train_ego_mlp(read_records(dataset, train_split), seed=seed)
        out = model.predict(np.stack([ego_features(r) for r in records]))
        preds = dict(zip(tokens, out))
    return _as_output(preds)
