"""The plugin system itself: hooks, allowlist, blocklist, duplicates, tracing, the CLI listing."""

import inspect
import json
import types

import pytest
from typer.testing import CliRunner

from llavida_core import hookspecs
from llavida_core.cli import make_app
from llavida_core.errors import PluginError, UserError
from llavida_core.hookspecs import hookimpl
from llavida_core.plugins import load_registry, make_plugin_manager


def _sample(hook_name, name):
    """The smallest object of the hook's kind named ``name`` (the registry refuses objects of another type)."""
    from llavida_core.plugins import kind_type

    kind = {hook: k for k, hook in hookspecs.KIND_HOOKS.items()}[hook_name]
    base = kind_type(kind)
    if kind == "tiler":
        return base(name=name)
    stubs = {method: lambda self, *args, **kwargs: None for method in base.__abstractmethods__}
    return type(f"Sample{kind.title()}", (base,), {"name": name, **stubs})()


def _plugin(**hooks):
    """A plugin module whose hooks register one sample object each: hooks = {hook_name: obj_name}."""
    mod = types.ModuleType("sample_plugin")
    for hook_name, obj_name in hooks.items():
        def impl(register, _n=obj_name, _hook=hook_name):
            register(_sample(_hook, _n))
        impl.__name__ = hook_name
        setattr(mod, hook_name, hookimpl(impl))
    return mod


@pytest.mark.parametrize("kind,hook_name", sorted(hookspecs.KIND_HOOKS.items()))
def test_every_hook_registers_its_kind(kind, hook_name):
    reg = load_registry(load_entry_points=False, extra_plugins=[(_plugin(**{hook_name: "x1"}), "sample")])
    assert reg.names(kind) == ["x1"]
    assert reg.get(kind, "x1").name == "x1"
    (row,) = [r for r in reg.all() if r.kind == kind]
    assert row.plugin == "sample"


def test_every_hookspec_has_a_kind_and_a_test():
    specs = {n for n, f in inspect.getmembers(hookspecs, inspect.isfunction) if n.startswith("register_")}
    # register_commands is no kind: tests/test_plugin_commands.py covers it
    assert specs == set(hookspecs.KIND_HOOKS.values()) | {"register_commands"}


def test_duplicate_name_names_both_plugins():
    a = _plugin(register_rewards="same")
    b = _plugin(register_rewards="same")
    with pytest.raises(PluginError) as err:
        load_registry(load_entry_points=False, extra_plugins=[(a, "alpha"), (b, "beta")])
    assert "alpha" in str(err.value) and "beta" in str(err.value) and "same" in str(err.value)


def test_registration_without_name_is_refused():
    mod = types.ModuleType("bad")

    @hookimpl
    def register_rewards(register):
        register(object())

    mod.register_rewards = register_rewards
    with pytest.raises(PluginError, match="bad_plugin"):
        load_registry(load_entry_points=False, extra_plugins=[(mod, "bad_plugin")])


def test_allowlist_env_limits_entry_points(monkeypatch):
    monkeypatch.setenv("LLAVIDA_LOAD_PLUGINS", "core")
    pm = make_plugin_manager()
    assert {pm.get_name(p) for p in pm.get_plugins()} == {"core"}
    monkeypatch.setenv("LLAVIDA_LOAD_PLUGINS", "")
    assert make_plugin_manager().get_plugins() == set()


def test_blocklist_disables_a_plugin():
    reg = load_registry(disabled=["core"])
    assert "l2" not in reg.names("reward")
    assert "core" not in {r.plugin for r in reg.all()}


def test_unknown_name_lists_known_ones():
    reg = load_registry(load_entry_points=False, extra_plugins=[(_plugin(register_rewards="l9"), "s")])
    with pytest.raises(UserError, match="known: l9"):
        reg.reward("nope")


def test_tracing_writes_hook_calls(capsys):
    load_registry(load_entry_points=False, extra_plugins=[(_plugin(register_rewards="t"), "s")], trace=True)
    assert "register_rewards" in capsys.readouterr().err


def test_plugins_are_not_loaded_at_import_time():
    # The CLI module builds nothing at import: the manager comes from the factory.
    from llavida_core import cli

    assert not any(type(v).__name__ == "PluginManager" for v in vars(cli).values())


def test_cli_plugins_list_json_and_disable():
    runner = CliRunner()
    out = runner.invoke(make_app(), ["plugins", "list", "--json"])
    assert out.exit_code == 0, out.output
    rows = json.loads(out.output)
    assert {"name", "kind", "plugin", "version"} <= set(rows[0])
    assert {r["kind"] for r in rows} <= set(hookspecs.KIND_HOOKS)
    assert ("reward", "l2") in {(r["kind"], r["name"]) for r in rows}
    out = runner.invoke(make_app(), ["--disable-plugin", "core", "plugins", "list", "--json"])
    assert ("reward", "l2") not in {(r["kind"], r["name"]) for r in json.loads(out.output)}


def test_main_prints_user_error_as_one_line_and_exits_2(monkeypatch, capsys):
    import typer

    from llavida_core import cli

    app = typer.Typer()

    @app.command()
    def boom():
        raise UserError("data.json: field 'x' is missing")

    @app.command()
    def other():
        pass

    monkeypatch.setattr(cli, "make_app", lambda **switches: app)  # main passes the switches it read from argv
    with pytest.raises(SystemExit) as exc:
        cli.main(["boom"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err == "error: data.json: field 'x' is missing\n"
