"""`llavida backbones list` and `llavida backbones inspect NAME`: the registered VLM adapters."""

from __future__ import annotations

import json

import typer

from llavida_core.backbone import PRESETS
from llavida_core.cli import get_registry


def backbone_row(registration) -> dict:
    """One backbone's listing: what it is, where it comes from, and its options schema."""
    backbone = registration.obj  # a Backbone: every field below is part of its ABC
    options = backbone.options
    return {"name": registration.name, "checkpoint": backbone.checkpoint, "template": backbone.template,
            "tiler": options.model_fields["tiler"].default, "plugin": registration.plugin,
            "version": registration.version, "presets": list(PRESETS), "options": options.model_json_schema()}


def listing(registry) -> list[dict]:
    return [backbone_row(registry.items["backbone"][name]) for name in registry.names("backbone")]


def list_command(ctx: typer.Context, as_json: bool = typer.Option(False, "--json", help="Machine-readable.")):
    """List backbones with their checkpoint, template, default tiler, plugin and presets."""
    rows = listing(get_registry(ctx))
    if as_json:
        typer.echo(json.dumps(rows, indent=2))
        return
    for row in rows:
        typer.echo(f"{row['name']:<12} {row['checkpoint']:<36} template={row['template']} "
                   f"tiler={row['tiler']} presets={','.join(row['presets'])} plugin={row['plugin']}")


def inspect_command(ctx: typer.Context, name: str = typer.Argument(..., help="Backbone name."),
                    source: str = typer.Option(None, "--source", help="Also load this local directory or hub "
                                               "id and report the loaded model."),
                    as_json: bool = typer.Option(False, "--json", help="Machine-readable.")):
    """Build the real architecture on the meta device (no weights): parameters and token counts."""
    backbone = get_registry(ctx).backbone(name)  # unknown name: UserError listing the known ones
    loaded = backbone.load(source) if source is not None else None  # fails fast, before the meta build
    info = backbone.inspect()
    if loaded is not None:
        info["loaded"] = {"source": source, "model_class": type(loaded.model).__name__,
                          "parameters": sum(p.numel() for p in loaded.model.parameters())}
    if as_json:
        typer.echo(json.dumps(info, indent=2))
        return
    for key, value in info.items():
        typer.echo(f"{key:<28} {value:,}" if isinstance(value, int) else f"{key:<28} {value}")


def register(app: typer.Typer) -> None:
    backbones = typer.Typer(help="Registered backbones (VLM adapters).", no_args_is_help=True)
    app.add_typer(backbones, name="backbones")
    backbones.command("list")(list_command)
    backbones.command("inspect")(inspect_command)
