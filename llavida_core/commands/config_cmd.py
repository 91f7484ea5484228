"""``llavida config show``: the resolved run config as YAML, without running anything."""

from __future__ import annotations

from pathlib import Path

import typer

# What each recipe profile sets (llavida_core/config.py PROFILES; tests/test_cli_usability.py keeps the numbers
# equal). A constant: building the help text must not import the config module (pydantic) on every command.
PROFILE_HELP = ("Recipe profile: paper (the paper's values; the default with --model); demo (the default with "
                "--preset tiny: 120 synthetic scenes, front view, cm_fixed answers, SFT 2000 steps at lr 0.002 "
                "(llava_next 0.004), "
                "eval on 120 samples); test (the default with --preset test: 2 scenes, SFT 4 steps, eval on 8 "
                "samples). `llavida config show --profile NAME` prints all of it.")


def show_command(
    config: Path = typer.Option(None, "--config", help="A run config YAML merged over the profile."),  # noqa: B008
    sets: list[str] = typer.Option(None, "--set", help="KEY=VALUE over the resolved config (dotted key, "  # noqa: B008
                                   "YAML value; repeatable)."),
    profile: str = typer.Option(None, "--profile", help=PROFILE_HELP),
    preset: str = typer.Option(None, "--preset", help="test | tiny: selects its profile, as in train."),
    backbone: str = typer.Option(None, "--backbone", help="Backbone plugin name (as in train)."),
):
    """Print the config `llavida train` would run with these flags (RUN/config.yaml), running nothing."""
    from llavida_core.config import deep_merge, dump_yaml, parse_sets, resolve

    overrides = {k: v for k, v in {"preset": preset, "backbone": backbone}.items() if v is not None}
    cfg = resolve(file=config, overrides=deep_merge(overrides, parse_sets(sets)), profile=profile)
    typer.echo(dump_yaml(cfg), nl=False)


def register(app: typer.Typer) -> None:
    group = typer.Typer(help="Run configs (profiles, --config, --set) without running them.", no_args_is_help=True)
    app.add_typer(group, name="config")
    group.command("show")(show_command)
