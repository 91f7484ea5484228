"""Plugins that misbehave: one line (a UserError, exit 2 in the CLI) naming the plugin and its hook or method.

A hook that raises, a wrong hook signature, a hook without @hookimpl or of a name no hookspec has, an object of
the wrong type registered, a reward whose value is not a finite float, a perception provider returning
malformed objects, LLAVIDA_PLUGIN_MODULES naming an installed plugin's module, unknown names in the switches,
and --disable-plugin switching off a plugin that fails at import (docs/guarantees.md "Plugins").
"""

from __future__ import annotations

import re
import sys
import types

import numpy as np
import pytest
from data_fixtures import run_cli, synth_root  # noqa: F401  (session fixture)
from pydantic import BaseModel, ConfigDict

from llavida_core.answer import parse_answer
from llavida_core.errors import PluginError, UserError
from llavida_core.hookspecs import hookimpl
from llavida_core.perception import ObjectState, PerceptionProvider, check_objects
from llavida_core.plugins import load_registry
from llavida_core.reward import ComposedReward, Reward, Target, compose

GT = np.zeros((6, 2))
MASK = np.ones((6, 2))


def _module(name: str, **hooks) -> types.ModuleType:
    mod = types.ModuleType(name)
    for hook_name, fn in hooks.items():
        fn.__name__ = hook_name
        setattr(mod, hook_name, hookimpl(fn) if fn.__dict__.get("marked", True) else fn)
    return mod


def _load(mod, name="misfit"):
    return load_registry(load_entry_points=False, extra_plugins=[(mod, name)])


def _one_line(err) -> str:
    text = str(err.value)
    assert "\n" not in text, text
    return text


# ---------------------------------------------------------------- hooks
def test_a_hook_that_raises_names_the_plugin_and_the_hook():
    def register_rewards(register):
        raise KeyError("weights.bin")

    with pytest.raises(PluginError) as err:
        _load(_module("m", register_rewards=register_rewards))
    text = _one_line(err)
    assert "plugin 'misfit'" in text and "register_rewards" in text and "KeyError" in text
    assert "--disable-plugin misfit" in text


def test_a_register_call_with_the_wrong_arguments_is_the_hook_raising():
    def register_rewards(register):
        register(object(), "extra")

    with pytest.raises(PluginError, match=r"plugin 'misfit': hook register_rewards raised TypeError"):
        _load(_module("m", register_rewards=register_rewards))


def test_a_wrong_hook_signature_is_one_line():
    def register_backbones(register, extra):
        pass

    with pytest.raises(PluginError) as err:
        _load(_module("m", register_backbones=register_backbones))
    text = _one_line(err)
    assert "plugin 'misfit'" in text and "register_backbones" in text and "extra" in text


def test_a_hook_name_no_hookspec_has_is_refused():
    def register_backbone(register):  # singular: a typo that would never be called
        pass

    with pytest.raises(PluginError) as err:
        _load(_module("m", register_backbone=register_backbone))
    assert "plugin 'misfit'" in _one_line(err) and "register_backbone'" in str(err.value)


def test_a_hook_without_hookimpl_is_refused():
    def register_rewards(register):
        raise AssertionError("never called")

    register_rewards.marked = False
    with pytest.raises(PluginError, match=r"plugin 'misfit' defines register_rewards without @hookimpl"):
        _load(_module("m", register_rewards=register_rewards))


def test_every_kind_has_a_class_and_the_shipped_plugins_register_instances_of_it():
    from llavida_core import hookspecs
    from llavida_core.plugins import kind_type

    assert set(hookspecs.KIND_TYPES) == set(hookspecs.KIND_HOOKS)
    rows = load_registry().all()
    assert {r.kind for r in rows} == set(hookspecs.KIND_HOOKS)
    assert all(isinstance(r.obj, kind_type(r.kind)) for r in rows)


class _Backbone:  # has a name but is no llavida_core.backbone.Backbone
    name = "fake"


class _L3(Reward):
    name = "l3"

    def score(self, answer, target):
        return 0.0


@pytest.mark.parametrize("hook_name, obj, expected", [
    ("register_backbones", _Backbone(), "llavida_core.backbone.Backbone"),
    ("register_backbones", _L3(), "llavida_core.backbone.Backbone"),  # a reward where a backbone goes
    ("register_rewards", _L3, "llavida_core.reward.Reward"),  # the class, not an instance
    ("register_perception", {"name": "gt2"}, "llavida_core.perception.PerceptionProvider"),
    ("register_tilers", "anyres", "llavida_core.tiler.Tiler"),
    ("register_templates", None, "llavida_core.template.ChatTemplate"),
])
def test_an_object_of_the_wrong_type_is_refused_at_registration(hook_name, obj, expected):
    def hook(register):
        register(obj)

    with pytest.raises(PluginError) as err:
        _load(_module("m", **{hook_name: hook}))
    text = _one_line(err)
    assert f"plugin 'misfit' ({hook_name})" in text and expected in text


# ---------------------------------------------------------------- rewards
class _OddOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")

    fail: bool = False
    returns: float | None = None


class _Returns(Reward):
    name = "odd"
    options = _OddOptions

    def __init__(self, value=None, error=None):
        self.value, self.error = value, error

    def score(self, answer, target):
        if self.error is not None:
            raise self.error
        return self.value

    def configure(self, settings):
        if settings.fail:
            raise ZeroDivisionError("division by zero")
        return self if settings.returns is None else settings.returns


def _odd_registry(reward: Reward):
    def register_rewards(register):
        register(reward)

    return _load(_module("odd_mod", register_rewards=register_rewards), "odd_plugin")


def _term(**options):
    from llavida_core.config import RewardTerm

    return RewardTerm(name="odd", options=options)


@pytest.mark.parametrize("value, needle", [
    (float("nan"), "returned nan"),
    (float("inf"), "returned inf"),
    ("0.5", "returned '0.5' (str)"),
    ([1.0], "returned [1.0] (list)"),
    (True, "returned True (bool)"),
    (np.array([0.1, 0.2]), "(ndarray)"),
])
def test_a_reward_value_must_be_a_finite_float(value, needle):
    reward = compose(_odd_registry(_Returns(value)), [_term()])
    with pytest.raises(PluginError) as err:
        reward.score(parse_answer("x"), Target(GT, MASK))
    text = _one_line(err)
    assert "reward 'odd' (plugin 'odd_plugin'): score()" in text and needle in text


def test_a_reward_that_raises_names_its_plugin():
    reward = compose(_odd_registry(_Returns(error=IndexError("index 6 is out of bounds"))), [_term()])
    with pytest.raises(PluginError, match=r"reward 'odd' \(plugin 'odd_plugin'\): score\(\) raised IndexError: "
                                          r"index 6"):
        reward.distance(parse_answer("x"), Target(GT, MASK))


@pytest.mark.parametrize("value, expected", [(None, None), (np.float32(0.5), 0.5), (2, 2.0), (np.int64(-3), -3.0)])
def test_numbers_of_any_numeric_type_and_none_are_rewards(value, expected):
    reward = compose(_odd_registry(_Returns(value)), [_term()])
    score = reward.score(parse_answer("x"), Target(GT, MASK))
    assert score == expected and (score is None or type(score) is float)


def test_a_weighted_sum_that_overflows_is_refused():
    reward = ComposedReward([(_Returns(1e308), 1e6)])
    with pytest.raises(UserError, match="not finite"):
        reward.score(parse_answer("x"), Target(GT, MASK))


@pytest.mark.parametrize("options, needle", [
    ({"fail": True}, r"configure\(\) raised ZeroDivisionError"),
    ({"returns": 0.5}, r"configure\(\) returned 0.5; expected a Reward"),
])
def test_a_reward_configure_that_misbehaves_names_its_plugin(options, needle):
    with pytest.raises(PluginError, match=r"reward 'odd' \(plugin 'odd_plugin'\): " + needle):
        compose(_odd_registry(_Returns(0.0)), [_term(**options)])


# ---------------------------------------------------------------- perception providers
class _OddProvider(PerceptionProvider):
    name = "odd"

    def configure(self, settings):
        raise KeyError("cache")

    def with_source(self, source):
        return source

    def objects(self, context, sample_token):
        return []


@pytest.mark.parametrize("source, needle", [
    (None, r"configure\(\) raised KeyError: 'cache'"),
    ("f.json", r"with_source\(\) returned 'f.json'; expected a PerceptionProvider"),
])
def test_a_provider_configure_or_with_source_that_misbehaves_names_its_plugin(source, needle):
    def register_perception(register):
        register(_OddProvider())

    registry = _load(_module("odd_p", register_perception=register_perception), "odd_plugin")
    with pytest.raises(PluginError) as err:
        registry.perception("odd", source=source)
    assert re.search(r"perception 'odd' \(plugin 'odd_plugin'\): " + needle, _one_line(err))


def test_a_provider_without_a_source_or_options_refuses_them_in_one_line():
    registry = load_registry()
    with pytest.raises(UserError, match=r"^perception provider 'gt' takes no source \(got 'gt:f.json'\)$"):
        registry.perception("gt", source="f.json")
    with pytest.raises(UserError, match=r"^perception gt: takes no options, got radius$"):
        registry.perception("gt", {"radius": 3})


def _obj(**changes) -> ObjectState:
    fields = dict(track_id="t1", category="vehicle.car", cls="car", position_bev=np.array([1.0, 5.0]),
                  velocity_bev=np.zeros(2), yaw_bev=0.0, size_wlh=np.array([1.8, 4.5, 1.5]),
                  history_bev=np.zeros((4, 2)), history_mask=np.ones(4))
    fields.update(changes)
    return ObjectState(**fields)


@pytest.mark.parametrize("objects, needle", [
    (None, "returned None, not a list of ObjectState"),
    ({"t1": 1}, "not a list of ObjectState"),
    ([{"track_id": "t1"}], "object 0 is {'track_id': 't1'}, not an ObjectState"),
    ([_obj(), _obj(position_bev=np.zeros(3))], "object 1 its position_bev is"),
    ([_obj(history_bev=[["1", "2"]] * 4)], "history_bev"),  # text numpy would read as numbers
    ([_obj(history_bev=[[1.0], [1.0, 2.0], [0, 0], [0, 0]])], "history_bev"),  # ragged
    ([_obj(future_bev=np.zeros((6, 3)))], "future_bev"),
    ([_obj(size_wlh=np.array([True, True, True]))], "size_wlh"),
    ([_obj(track_id=7)], "track_id is 7, not text"),
    ([_obj(yaw_bev="0.5")], "yaw_bev is '0.5', not a number"),
])
def test_malformed_provider_objects_are_refused(objects, needle):
    with pytest.raises(PluginError) as err:
        check_objects(objects, "perception 'odd': sample s1")
    text = _one_line(err)
    assert text.startswith("perception 'odd': sample s1: objects() returned") and needle in text


def test_well_formed_provider_objects_pass():
    objects = [_obj(), _obj(track_id="t2", future_bev=np.zeros((6, 2)), future_mask=np.ones(6), score=0.4)]
    assert check_objects(objects, "perception 'gt'") == objects


def test_a_build_with_a_provider_returning_malformed_objects_stops_with_one_line(synth_root, tmp_path):  # noqa: F811
    from llavida_core.data.builder import build_dataset
    from llavida_core.data.options import BuildOptions

    class Odd(PerceptionProvider):
        name = "odd"

        def objects(self, context, sample_token):
            return [_obj(velocity_bev=np.zeros((2, 2)))]

    def register_perception(register):
        register(Odd())

    registry = load_registry(extra_plugins=[(_module("p", register_perception=register_perception), "odd_p")])
    with pytest.raises(PluginError, match=r"perception 'odd'.*object 0 its velocity_bev is") as err:
        build_dataset(synth_root, "v1.0-mini", tmp_path / "DS", options=BuildOptions(perception="odd"),
                      registry=registry, progress=False)
    _one_line(err)
    assert not (tmp_path / "DS" / "metadata.json").exists()


# ---------------------------------------------------------------- the operator switches
BROKEN = "raise ImportError('cannot import name cuda_kernels')\n"


def test_disable_plugin_switches_off_a_plugin_module_that_fails_at_import(modules, monkeypatch):
    modules(guard_broken_mod=BROKEN)
    monkeypatch.setenv("LLAVIDA_PLUGIN_MODULES", "guard_broken_mod")
    with pytest.raises(PluginError) as err:
        load_registry()
    text = _one_line(err)
    assert "guard_broken_mod" in text and "cuda_kernels" in text and "--disable-plugin guard_broken_mod" in text
    registry = load_registry(disabled=["guard_broken_mod"])
    assert "guard_broken_mod" not in sys.modules  # never imported
    assert "l2" in registry.names("reward")


def test_an_entry_point_that_fails_at_import_is_named_and_can_be_disabled(modules, capsys):
    root = modules(guard_broken_ep=BROKEN)
    info = root / "guard_broken-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: guard-broken\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[llavida]\nbroken = guard_broken_ep\n")
    with pytest.raises(PluginError, match=r"plugin 'broken' cannot be loaded \(ImportError: cannot import name "
                                          r"cuda_kernels\); --disable-plugin broken starts without it"):
        load_registry()
    assert run_cli(["plugins", "list", "--json"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: plugin 'broken'") and err.count("\n") == 1
    assert run_cli(["--disable-plugin", "broken", "plugins", "list", "--json"]) == 0
    assert '"l2"' in capsys.readouterr().out and "guard_broken_ep" not in sys.modules


def test_plugin_modules_naming_an_installed_plugins_module_is_refused(monkeypatch):
    monkeypatch.setenv("LLAVIDA_PLUGIN_MODULES", "llavida_plugins.builtin")
    with pytest.raises(PluginError, match=r"plugin 'llavida_plugins.builtin': this module is already loaded as "
                                          r"plugin 'core'"):
        load_registry()
    monkeypatch.setenv("LLAVIDA_PLUGIN_MODULES", "brevity_reward,brevity_reward")
    with pytest.raises(PluginError, match="already loaded as plugin 'brevity_reward'"):
        load_registry()


def test_unknown_names_in_the_switches_are_refused(monkeypatch, capsys):
    with pytest.raises(PluginError, match=r"--disable-plugin 'qwen25v1': no plugin of that name; known: .*qwen25vl"):
        load_registry(disabled=["qwen25v1"])
    monkeypatch.setenv("LLAVIDA_LOAD_PLUGINS", "core,perception-gt")
    with pytest.raises(PluginError, match=r"LLAVIDA_LOAD_PLUGINS: no installed plugin 'perception-gt'; installed: "
                                          r".*perception_gt"):
        load_registry()
    monkeypatch.delenv("LLAVIDA_LOAD_PLUGINS")
    assert run_cli(["--disable-plugin", "nope", "plugins", "list"]) == 2
    assert capsys.readouterr().err.startswith("error: --disable-plugin 'nope': no plugin of that name")
    # names that exist but are not loaded are fine: an installed plugin outside the allowlist, a module plugin
    monkeypatch.setenv("LLAVIDA_LOAD_PLUGINS", "core")
    monkeypatch.setenv("LLAVIDA_PLUGIN_MODULES", "brevity_reward")
    registry = load_registry(disabled=["qwen25vl", "brevity_reward"])
    assert {r.plugin for r in registry.all()} == {"core"} and "brevity" not in registry.names("reward")


def test_a_misbehaving_plugin_in_the_cli_is_one_line_and_exit_2(modules, monkeypatch, capsys):
    modules(guard_raising=("from llavida_core.hookspecs import hookimpl\n\n@hookimpl\n"
                           "def register_tilers(register):\n    raise RuntimeError('tiler table missing')\n"))
    monkeypatch.setenv("LLAVIDA_PLUGIN_MODULES", "guard_raising")
    assert run_cli(["backbones", "list"]) == 2
    err = capsys.readouterr().err
    assert err == ("error: plugin 'guard_raising': hook register_tilers raised RuntimeError: tiler table missing; "
                   "--disable-plugin guard_raising starts without it\n")
    assert run_cli(["--disable-plugin", "guard_raising", "backbones", "list"]) == 0
