"""The conformance kit's reward and perception checks (llavida_core/testing.py), one pytest item per check,
over every built-in reward and perception provider and the third-party test reward; and the kit catching
plugins that break the contract."""

from __future__ import annotations

import functools
import tempfile
from pathlib import Path

import brevity_reward
import numpy as np
import pytest
from pydantic import BaseModel

from llavida_core import testing
from llavida_core.errors import UserError
from llavida_core.perception import ObjectState, PerceptionProvider
from llavida_core.plugins import load_registry
from llavida_core.reward import L2Reward, Reward
from llavida_core.testing import Check, check_perception, check_reward, checks, parametrize_with_checks

REGISTRY = load_registry()
REWARDS = [REGISTRY.get("reward", name) for name in REGISTRY.names("reward")]


@functools.cache
def _world():
    """A synthetic nuScenes root (2 scenes, no images), its first val scene's context and a clean detections
    file for ``bevformer``; built once, by the first check that needs it."""
    from llavida_core.data.builder import PerceptionContext
    from llavida_core.data.nuscenes_reader import NuScenesReader
    from llavida_core.data.options import BuildOptions
    from llavida_core.data.synth import synthesize
    from llavida_core.io import write_json
    from llavida_plugins.perception_bevformer.noisy import NoiseConfig, make_noisy_detections

    folder = tempfile.TemporaryDirectory()  # lives as long as the cache (the test session)
    root = Path(folder.name) / "nuscenes"
    synthesize(root, scenes=2, version="v1.0-mini", seed=0, density=6, images=False)
    reader = NuScenesReader(root, "v1.0-mini")
    scene = reader.scene_splits()["val"][0]
    sd = reader.scene_data(scene, "val")
    clean = NoiseConfig(position_sigma_m=0.0, yaw_sigma_rad=0.0, velocity_sigma_mps=0.0, miss_rate=0.0,
                        confusion_rate=0.0, false_positives_per_sample=0.0, missing_samples=0)
    detections = Path(folder.name) / "results_nusc.json"
    write_json(detections, make_noisy_detections(reader.nusc, config=clean, seed=0))
    context = PerceptionContext(sd, reader, BuildOptions())
    return folder, (context, [kf.token for kf in sd.keyframes[:4]]), str(detections)


def _sample():
    return _world()[1]


def _detections():
    return _world()[2]


PERCEPTION = [(REGISTRY.get("perception", "gt"), {"sample": _sample}),
              (REGISTRY.get("perception", "bevformer"), {"sample": _sample, "source": _detections})]


@parametrize_with_checks([*REWARDS, brevity_reward.BrevityReward(), *PERCEPTION])
def test_builtin_plugins_pass_the_kit(plugin, check):
    check(plugin)


def test_the_kit_covers_every_builtin_reward_and_provider():
    assert {r.name for r in REWARDS} == {"l2", "collision", "format", "drivable", "pdms"}
    assert {p.name for p, _ in PERCEPTION} == set(REGISTRY.names("perception")) == {"gt", "bevformer"}


def test_one_item_per_check_with_readable_ids():
    mark = parametrize_with_checks([L2Reward(), (REGISTRY.get("perception", "gt"), {"sample": _sample})])
    names, pairs = mark.args
    assert names == "plugin, check" and all(isinstance(c, Check) for _, c in pairs)
    assert mark.kwargs["ids"] == [
        "l2-check_reward_declaration", "l2-check_reward_options", "l2-check_reward_configure",
        "l2-check_reward_score", "gt-check_perception_declaration", "gt-check_perception_options",
        "gt-check_perception_configure", "gt-check_perception_source", "gt-check_perception_objects"]
    # without a sample, no check on objects
    assert [c.name for c in checks(REGISTRY.get("perception", "gt"))][-1] == "check_perception_source"


def test_backbones_get_one_item_per_conformance_check():
    import fourth_backbone

    backbone = load_registry(extra_plugins=[(fourth_backbone, "fourth")]).backbone("qwen2vl_fourth")
    ids = parametrize_with_checks([backbone]).kwargs["ids"]
    assert ids[:2] == ["qwen2vl_fourth-check_forward_backward(n_images=1)",
                       "qwen2vl_fourth-check_forward_backward(n_images=6)"]
    assert len(ids) == 2 + len(testing.SIMPLE_CHECKS) - 1 + len(testing.DIRECTORY_CHECKS)
    (module_keys,) = [c for c in checks(backbone) if c.name == "check_module_keys"]
    module_keys(backbone)  # builds the test preset and runs the check on it


def test_checks_refuse_what_they_cannot_check():
    with pytest.raises(TypeError, match="no check takes sample"):
        checks(L2Reward(), sample=_sample)
    with pytest.raises(TypeError, match="no checks for str"):
        checks("l2")


def test_check_reward_and_check_perception_run_every_check():
    check_reward(REGISTRY.get("reward", "collision"), options={"protocol": "stp3"})
    check_perception(REGISTRY.get("perception", "bevformer"), options={"score_threshold": 0.5})


# ---------------------------------------------------------------- the kit catches what breaks the contract
class _Loose(BaseModel):  # unknown options would pass silently
    per_chars: float = 1.0


class _LooseReward(L2Reward):
    name = "loose"
    options = _Loose


class _NaNReward(L2Reward):
    name = "nan"

    def score(self, answer, target):
        return float("nan")


class _SelfReward(L2Reward):
    name = "self"

    def configure(self, settings):
        self.settings = settings  # configures the registered object itself
        return self


class _MutatingReward(L2Reward):
    name = "mutating"

    def score(self, answer, target):
        target.gt_traj += 1.0
        return 0.0


class _HandParsed(L2Reward):
    name = "hand"

    def parse_options(self, options):
        if options:
            raise UserError("bad\noptions")
        return super().parse_options(options)


@pytest.mark.parametrize("reward, needle", [
    (_LooseReward(), "extra='forbid'"),
    (_NaNReward(), "nan scored nan"),
    (_SelfReward(), "a copy"),
    (_MutatingReward(), "changed the target"),
    (_HandParsed(), "one line"),
])
def test_check_reward_fails_a_reward_that_breaks_the_contract(reward, needle):
    assert isinstance(reward, Reward)
    with pytest.raises(AssertionError, match=needle):
        check_reward(reward)


def _object(future: bool) -> ObjectState:
    return ObjectState(track_id="t1", category="vehicle.car", cls="car", position_bev=np.array([1.0, 5.0]),
                       velocity_bev=np.zeros(2), yaw_bev=0.0, size_wlh=np.array([1.8, 4.5, 1.5]),
                       history_bev=np.zeros((4, 2)), history_mask=np.ones(4),
                       future_bev=np.zeros((6, 2)) if future else None, future_mask=np.ones(6) if future else None)


class _Provider(PerceptionProvider):
    name = "toy"

    def __init__(self, objects):
        self._objects = objects

    def objects(self, context, sample_token):
        return list(self._objects)


class _Counting(_Provider):
    name = "counting"

    def objects(self, context, sample_token):
        self._objects = [*self._objects, _object(False)]  # one more each call
        return list(self._objects)


@pytest.mark.parametrize("provider, needle", [
    (_Provider([_object(True)]), "provides_future"),  # a future it says it does not provide
    (_Provider([]), "no objects"),
    (_Counting([]), "other objects the second time"),
])
def test_check_perception_fails_a_provider_that_breaks_the_contract(provider, needle):
    check_perception(provider)  # the checks without data pass
    with pytest.raises(AssertionError, match=needle):
        check_perception(provider, sample=(None, ["s1"]))


def test_a_provider_that_takes_no_source_passes_the_source_check_with_the_default_refusal():
    provider = _Provider([_object(False)])
    with pytest.raises(UserError, match=r"^perception provider 'toy' takes no source \(got 'toy:f'\)$"):
        provider.with_source("f")
    check_perception(provider, sample=(None, ["s1", "s2"]))
