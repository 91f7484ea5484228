"""The build's side of the labeler kind: the ego kinematics each keyframe's labeler sees, the rule-based labeler
(``rule``: :func:`llavida_core.data.meta_actions.meta_actions` behind the interface, unchanged), and the
labeler a build's options choose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from llavida_core.data.ego import check_state
from llavida_core.data.meta_actions import MetaActionConfig, meta_actions
from llavida_core.geometry import yaw_from_quat
from llavida_core.labeler import WINDOW_KEYFRAMES, EgoWindow, MetaActionLabeler, MetaActions, check_labels


class RuleLabeler(MetaActionLabeler):
    """The rule-based labeler of paper appendix A.1 (per-second yaw and speed deltas); its options are the
    thresholds (``data.options.thresholds``, docs/data-format.md "Meta-actions")."""

    name = "rule"
    options = MetaActionConfig

    def label(self, window: EgoWindow) -> MetaActions:
        per, cum, mask = meta_actions(window.yaw_global, window.speed, window.pos_global, window.n_valid,
                                      self.settings or MetaActionConfig())
        return MetaActions(per, cum, mask)


@dataclass
class SceneKinematics:
    """Per keyframe of a scene: time (s), ego pose yaw and position, and the pose-based speed and yaw rate."""

    t: np.ndarray
    yaw: np.ndarray
    pos: np.ndarray
    speed: np.ndarray
    yaw_rate: np.ndarray
    tokens: list[str]

    def windows(self) -> list[EgoWindow]:
        """Every keyframe's window: itself and the six after it, the last keyframe repeated past the end."""
        n = len(self.t)
        out = []
        for i in range(n):
            pad = np.arange(i, i + WINDOW_KEYFRAMES).clip(max=n - 1)
            out.append(EgoWindow(self.yaw[pad], self.speed[pad], self.pos[pad], self.yaw_rate[pad],
                                 min(WINDOW_KEYFRAMES, n - i), self.tokens[i]))
        return out


def scene_kinematics(sd, pose_file) -> SceneKinematics:
    """The kinematics of ``sd``'s keyframes from its poses (an unphysical speed names ``pose_file`` and the
    sample)."""
    kfs = sd.keyframes
    t_kf = np.array([k.timestamp for k in kfs], dtype=np.float64) * 1e-6
    yaw_kf = yaw_from_quat(np.array([k.ego_pose["rotation"] for k in kfs], dtype=np.float64))
    pos_kf = np.array([k.ego_pose["translation"][:2] for k in kfs], dtype=np.float64)
    speed_kf = np.array([sd.poses.speed(t) for t in t_kf])
    for kf, v in zip(kfs, speed_kf):  # the meta-actions' speeds come from the poses, whatever the state's source
        check_state(v, 0.0, 0.0, f"{pose_file}: poses at sample {kf.token}")
    yaw_rate_kf = np.array([sd.poses.yaw_rate(t) for t in t_kf])
    return SceneKinematics(t_kf, yaw_kf, pos_kf, speed_kf, yaw_rate_kf, [k.token for k in kfs])


def label_scene(labeler: MetaActionLabeler, kin: SceneKinematics, scene_name: str) -> list[tuple]:
    """``(per_interval, cumulative, mask)`` of every keyframe, checked (a malformed answer names the labeler,
    the scene and the sample)."""
    windows = kin.windows()
    results = labeler.label_many(windows)
    if not isinstance(results, list) or len(results) != len(windows):
        raise _bad_count(labeler, scene_name, results, len(windows))
    return [check_labels(r, f"labeler {labeler.name!r}: scene {scene_name} sample {w.sample_token}")
            for r, w in zip(results, windows)]


def _bad_count(labeler, scene_name: str, results, n: int):
    from llavida_core.errors import UserError, brief_repr

    return UserError(f"labeler {labeler.name!r}: scene {scene_name}: label_many returned {brief_repr(results)} for "
                     f"{n} keyframes (expected a list of {n} MetaActions)")


def build_labeler(options, registry) -> MetaActionLabeler:
    """The configured labeler of a build's options (``thresholds`` are the rule labeler's options)."""
    return registry.labeler(options.labeler.name, options.labeler_options())


def labeler_summary(described: dict | None) -> str:
    """``'rule'`` or ``'model' (weights 0123456789ab)``: a labeler as a mismatch message names it."""
    if not described:
        return "'rule'"
    digest = described.get("weights_sha256")
    return f"{described.get('name')!r}" + (f" (weights {digest[:12]})" if isinstance(digest, str) else "")
