"""Commands from plugins (the ``register_commands(cli)`` hook): the built-in ones come from the core plugin and
are the README's table; a local plugin module adds one that ``llavida`` runs; the switches (read from argv
before click parses it) turn a plugin's commands off, never the built-in ones; a plugin whose hook fails or
takes a taken name is one line naming it."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import typer
from data_fixtures import run_cli
from typer.testing import CliRunner

from llavida_core.cli import command_names, make_app, root_switches
from llavida_core.plugins import load_registry

ROOT = Path(__file__).resolve().parent.parent


def readme_table() -> dict[str, set[str]]:
    """README.md "Commands": ``{root command: its subcommands}`` (empty for a plain command)."""
    section = (ROOT / "README.md").read_text(encoding="utf-8").split("\n## Commands\n", 1)[1].split("\n## ", 1)[0]
    table: dict[str, set[str]] = {}
    for line in section.splitlines():
        if not line.startswith("| `llavida "):
            continue
        spans = [s.replace("\\|", "|").split() for s in re.findall(r"`([^`]+)`", line.split(" | ")[0])]
        first = spans[0][1:]  # after `llavida`
        if first[0].startswith("--"):  # `llavida --version`
            continue
        if len(first) > 1 and not first[1].startswith(("-", "[")):  # `backbones list` / `inspect NAME`
            table[first[0]] = {*first[1].split("|"), *(s[0] for s in spans[1:])}
        else:  # `build-dataset` / `export-gt`: more root commands
            table.update({s[0] if s[0] != "llavida" else s[1]: set() for s in spans})
    return table


def tree(app: typer.Typer) -> dict[str, set[str]]:
    root = typer.main.get_command(app)
    return {name: set(getattr(cmd, "commands", {})) for name, cmd in root.commands.items()}


def test_the_built_in_commands_are_the_readme_table():
    table = readme_table()
    assert {"train", "build-dataset", "export-llava", "ablate", "bench"} <= set(table)  # the parser reads it
    assert table["bench"] == {"evaluator", "latency", "sampling", "answer-tokens"}
    app = make_app()
    assert tree(app) == table
    assert sorted(command_names(app)) == sorted(table)  # the reader of the duplicate check sees each once


def test_a_local_plugin_module_adds_a_command_that_runs(monkeypatch, capsys):
    monkeypatch.setenv("LLAVIDA_PLUGIN_MODULES", "hello_command")
    assert run_cli(["hello", "--name", "ada"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("hello ada; rewards: ") and "l2" in out  # it reads the registry like a built-in
    assert tree(make_app()) == {**readme_table(), "hello": set()}  # added, the built-in ones unchanged


def test_the_console_script_runs_a_plugin_command():
    env = {**os.environ, "PYTHONPATH": str(ROOT / "tests"), "LLAVIDA_PLUGIN_MODULES": "hello_command"}
    script = Path(sys.executable).with_name("llavida")
    out = subprocess.run([str(script), "hello", "--name", "bo"], capture_output=True, text=True, env=env,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("hello bo; rewards: ")


def test_the_switches_turn_a_plugins_commands_off_never_the_built_in_ones(monkeypatch, capsys):
    monkeypatch.setenv("LLAVIDA_PLUGIN_MODULES", "hello_command")
    for switch in (["--disable-plugin", "hello_command"], ["--disable-plugin=hello_command"]):
        assert run_cli([*switch, "hello"]) == 2  # click's usage error: no such command
        assert "No such command 'hello'" in capsys.readouterr().err
    # core left out: its tilers, rewards and labelers go, its commands (the CLI itself) stay
    assert run_cli(["--disable-plugin", "core", "plugins", "list"]) == 0
    assert not re.search(r"\bl2\b", capsys.readouterr().out)
    monkeypatch.setenv("LLAVIDA_LOAD_PLUGINS", "")
    assert tree(make_app()) == {**readme_table(), "hello": set()}
    assert tree(make_app(disabled=["hello_command"])) == readme_table()


def test_root_switches_are_read_before_the_command_word():
    argv = ["--trace-plugins", "--disable-plugin", "a", "--disable-plugin=b", "train", "--disable-plugin", "c"]
    assert root_switches(argv) == (["a", "b"], True)
    assert root_switches(["train", "--trace-plugins"]) == ([], False)
    assert root_switches(["--disable-plugin"]) == ([], False)  # click reports the missing value


def test_tracing_sees_the_command_hook(capsys):
    assert run_cli(["--trace-plugins", "--help"]) == 0
    assert "register_commands" in capsys.readouterr().err


def test_a_registry_given_to_make_app_brings_its_plugins_commands():
    import hello_command

    registry = load_registry(load_entry_points=False, extra_plugins=[(hello_command, "hello")])
    result = CliRunner().invoke(make_app(registry=registry), ["hello"])
    assert result.exit_code == 0 and result.output == "hello world; rewards: \n"  # core's rewards not loaded
    assert "train" in tree(make_app(registry=registry))  # core's commands still there


HOOK = "from llavida_core.hookspecs import hookimpl\n\n"


@pytest.mark.parametrize("source, message", [
    (HOOK + "@hookimpl\ndef register_commands(cli):\n    raise RuntimeError('no such group')\n",
     "plugin 'cmd_bad': hook register_commands raised RuntimeError: no such group; --disable-plugin cmd_bad "
     "starts without it"),
    (HOOK + "@hookimpl\ndef register_commands(cli):\n    cli.command('train')(lambda: None)\n",
     "command 'train' is registered twice: by plugin 'core' and by plugin 'cmd_bad'; --disable-plugin cmd_bad "
     "starts without it"),
    (HOOK + "@hookimpl\ndef register_commands(cli, extra):\n    pass\n", "plugin 'cmd_bad': "),
    ("def register_commands(cli):\n    pass\n",
     "plugin 'cmd_bad' defines register_commands without @hookimpl"),
], ids=["raises", "taken-name", "signature", "no-hookimpl"])
def test_a_plugin_whose_commands_fail_is_one_line_naming_it(source, message, modules, monkeypatch, capsys):
    modules(cmd_bad=source)
    monkeypatch.setenv("LLAVIDA_PLUGIN_MODULES", "cmd_bad")
    assert run_cli(["--help"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {message}") and err.count("\n") == 1, err
    assert run_cli(["--disable-plugin", "cmd_bad", "--help"]) == 0
    assert "synth-nuscenes" in capsys.readouterr().out


@pytest.mark.parametrize("switches, managers", [([], 1), (["--disable-plugin", "perception_bevformer"], 1)])
def test_a_command_uses_the_plugin_manager_its_commands_came_from(monkeypatch, capsys, switches, managers):
    """The registry of a command is collected from the manager ``main`` built for the commands (one scan of the
    installed plugins per call), with the same switches honoured."""
    import json

    from llavida_core import plugins

    made = []
    real = plugins.make_plugin_manager
    monkeypatch.setattr(plugins, "make_plugin_manager", lambda **kw: made.append(kw) or real(**kw))
    assert run_cli([*switches, "plugins", "list", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert len(made) == managers
    assert ("perception_bevformer" in {r["plugin"] for r in rows}) is not bool(switches)
