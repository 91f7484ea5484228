"""`llavida plugins list`: what the loaded plugins registered."""

from __future__ import annotations

import json

import typer

from llavida_core.cli import get_registry


def _options_schema(obj) -> dict | None:
    options = getattr(obj, "options", None)
    if options is not None and hasattr(options, "model_json_schema"):
        return options.model_json_schema()
    return None


def listing(registry) -> list[dict]:
    rows = []
    for reg in registry.all():
        row = {"name": reg.name, "kind": reg.kind, "plugin": reg.plugin, "version": reg.version}
        schema = _options_schema(reg.obj)
        if schema is not None:
            row["options"] = schema
        rows.append(row)
    return rows


def register(app: typer.Typer) -> None:
    plugins = typer.Typer(help="Installed plugins and what they registered.", no_args_is_help=True)
    app.add_typer(plugins, name="plugins")

    @plugins.command("list")
    def list_(ctx: typer.Context, as_json: bool = typer.Option(False, "--json", help="Machine-readable.")):
        """List registered backbones, templates, tilers, perception providers, rewards and labelers."""
        rows = listing(get_registry(ctx))
        if as_json:
            typer.echo(json.dumps(rows, indent=2))
            return
        for row in rows:
            typer.echo(f"{row['kind']:<11} {row['name']:<20} plugin={row['plugin']} version={row['version']}")
