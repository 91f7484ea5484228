"""`llavida synth-nuscenes`: a synthetic dataroot in the nuScenes format (demo and test data)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from llavida_core.errors import UserError


def synth_nuscenes_command(
    output: Annotated[Path, typer.Option("--output", help="Dataroot to write (created if missing).")],
    scenes: Annotated[int, typer.Option("--scenes", help="Number of scenes (mini: up to 10).")] = 3,
    version: Annotated[str, typer.Option("--version", help="v1.0-mini or v1.0-trainval.")] = "v1.0-mini",
    seed: Annotated[int, typer.Option("--seed", help="Same seed and options, byte-identical files.")] = 0,
    density: Annotated[int, typer.Option(
        "--density", help="Agents near the ego (within 50 m) per keyframe; nuScenes-like: 60.")] = 12,
    image_size: Annotated[str, typer.Option("--image-size", help="Camera image size WxH.")] = "320x180",
    no_images: Annotated[bool, typer.Option(
        "--no-images", help="Tables, CAN bus and map only: no JPEG, no LIDAR_TOP file.")] = False,
    jpeg_quality: Annotated[int, typer.Option("--jpeg-quality", help="JPEG quality 1..95.")] = 50,
    render: Annotated[str, typer.Option(
        "--render", help="all | front: draw only CAM_FRONT, the other cameras get a blank image.")] = "all",
    as_json: Annotated[bool, typer.Option("--json", help="Print the full summary as JSON.")] = False,
):
    """Write a synthetic nuScenes dataset that the nuscenes-devkit loads (tables, images, CAN bus)."""
    from llavida_core.data.synth import synthesize
    from llavida_core.data.synth.rig import parse_image_size

    try:
        size = parse_image_size(image_size)
    except ValueError:
        raise UserError(f"--image-size must look like 320x180 (16x9 .. 1600x900), got {image_size!r}") from None
    if render not in ("all", "front"):
        raise UserError(f"--render must be all or front, not {render!r}")
    summary = synthesize(output, scenes=scenes, version=version, seed=seed, density=density,
                         image_size=size, images=not no_images, jpeg_quality=jpeg_quality, progress=True,
                         render_cameras=("CAM_FRONT",) if render == "front" else None)
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
        return
    apk = summary["annotations_per_keyframe"]
    typer.echo(f"wrote {summary['version']} at {summary['root']}: {len(summary['scenes'])} scenes "
               f"(train {summary['splits']['train']}, val {summary['splits']['val']}), "
               f"{summary['tables']['sample']} keyframes, {summary['tables']['sample_annotation']} annotations "
               f"({apk['mean']} per keyframe, min {apk['min']}), {summary['files']} files, "
               f"{summary['bytes'] / 1e6:.1f} MB")


def register(app: typer.Typer) -> None:
    app.command("synth-nuscenes")(synth_nuscenes_command)
