"""`llavida plugins list`: what the loaded plugins registered."""

from __future__ import annotations

import json

import typer

from llavida_core.cli import get_registry

# The kinds whose class declares a pydantic ``options`` class (the ABCs in hookspecs.KIND_TYPES). Templates
# (jinja text) and tilers (declarative data, chosen through a backbone's options) take none.
OPTIONS_KINDS = ("backbone", "perception", "reward", "labeler")


def _options_schema(kind: str, obj) -> dict | None:
    """The JSON schema of the options ``obj`` declares, None for a kind without options."""
    return obj.options.model_json_schema() if kind in OPTIONS_KINDS else None


def listing(registry) -> list[dict]:
    rows = []
    for reg in registry.all():
        row = {"name": reg.name, "kind": reg.kind, "plugin": reg.plugin, "version": reg.version}
        schema = _options_schema(reg.kind, reg.obj)
        if schema is not None:
            row["options"] = schema
        rows.append(row)
    return rows


def list_command(ctx: typer.Context, as_json: bool = typer.Option(False, "--json", help="Machine-readable.")):
    """List registered backbones, templates, tilers, perception providers, rewards and labelers."""
    rows = listing(get_registry(ctx))
    if as_json:
        typer.echo(json.dumps(rows, indent=2))
        return
    for row in rows:
        typer.echo(f"{row['kind']:<11} {row['name']:<20} plugin={row['plugin']} version={row['version']}")


def register(app: typer.Typer) -> None:
    plugins = typer.Typer(help="Installed plugins and what they registered.", no_args_is_help=True)
    app.add_typer(plugins, name="plugins")
    plugins.command("list")(list_command)
