"""`llavida build-dataset`, `llavida export-gt`, `llavida export-llava` (NuScenes-TP, docs/data-format.md)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from llavida_core.errors import UserError


def build_dataset_command(
    ctx: typer.Context,
    dataroot: Path = typer.Option(..., "--dataroot", help="nuScenes root (holds VERSION/ and samples/)."),  # noqa: B008
    version: str = typer.Option("v1.0-trainval", "--version", help="v1.0-mini | v1.0-trainval"),
    output: Path = typer.Option(..., "--output", help="Dataset directory to write (DS)."),  # noqa: B008
    split: str = typer.Option("all", "--split", help="train | val | all"),
    options_file: Path = typer.Option(None, "--options", help="YAML/JSON of build options "  # noqa: B008
                                      "(docs/data-format.md: prompt.layout, prompt.views, direct_ratio, ...)."),
    sets: list[str] = typer.Option(None, "--set", help="KEY=VALUE over --options (dotted key, YAML value; "  # noqa: B008
                                   "repeatable), e.g. --set prompt.views=front --set prompt.ablations.ego=false."),
    perception: str = typer.Option(None, "--perception", help="Perception provider (gt, or NAME:SOURCE)."),
    detections: Path = typer.Option(None, "--detections",  # noqa: B008
                                    help="Detection-submission JSON (results_nusc.json) for --perception bevformer."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a build made with other options."),
    workers: int = typer.Option(1, "--workers", help="Build scenes in this many processes (same output)."),
):
    """Build NuScenes-TP records, metadata and evaluation GT from a nuScenes dataroot."""
    from llavida_core.cli import get_registry
    from llavida_core.config import deep_merge, load_yaml, parse_sets
    from llavida_core.data.builder import build_dataset

    fields = load_yaml(options_file, "build options file") if options_file is not None else {}
    if perception is not None or detections is not None:
        name = perception or fields.get("perception", "gt")
        if detections is not None:
            if ":" in name:
                raise UserError("give the detections file either as --perception NAME:FILE or with --detections, "
                                "not both")
            name = f"{name}:{detections.resolve()}"
        fields["perception"] = name
    options = build_options(deep_merge(fields, parse_sets(sets)))
    summary = build_dataset(dataroot, version, output, split=split, options=options, overwrite=overwrite,
                            registry=get_registry(ctx), workers=workers)
    print(json.dumps(summary, indent=2))


def build_options(fields: dict):
    """``BuildOptions`` from a mapping; a bad key or value is one line naming it."""
    from pydantic import ValidationError

    from llavida_core.data.options import BuildOptions

    try:
        return BuildOptions.model_validate(fields)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(map(str, first["loc"])) or "(top level)"
        if first["type"] == "extra_forbidden":
            raise UserError(f"option {where}: unknown build option") from None
        raise UserError(f"option {where}: {first['msg']}") from None


def export_gt_command(
    dataset: Path = typer.Option(..., "--dataset", help="A built dataset directory (DS)."),  # noqa: B008
    fmt: str = typer.Option("agentdriver", "--format", help="agentdriver"),
    output: Path = typer.Option(..., "--output", help="Folder for the four pickles."),  # noqa: B008
    split: str = typer.Option("val", "--split", help="train | val"),
):
    """Write the evaluation GT in the Agent-Driver layout (gt_traj.pkl, ..., uniad_gt_seg.pkl)."""
    from llavida_core.data.export import export_gt

    for path in export_gt(dataset, output, split=split, fmt=fmt):
        print(path)


def export_llava_command(
    dataset: Path = typer.Option(..., "--dataset", help="A built dataset directory (DS)."),  # noqa: B008
    output: Path = typer.Option(..., "--output", help="JSON file to write."),  # noqa: B008
    split: str = typer.Option("train", "--split", help="train | val"),
):
    """Write LLaVA-style conversation JSON ({id, image, conversations}) for LLaVA-style trainers."""
    from llavida_core.data.export import export_llava

    n = export_llava(dataset, output, split=split)
    print(f"{n} conversations -> {output}", file=sys.stderr)


def register(app: typer.Typer) -> None:
    app.command("build-dataset")(build_dataset_command)
    app.command("export-gt")(export_gt_command)
    app.command("export-llava")(export_llava_command)
