"""`llavida perception check`: coverage, score histogram and precision / recall of a detection file."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from llavida_core.detections import DEFAULT_SCORE_THRESHOLD
from llavida_core.errors import UserError

SPLITS = ("train", "val", "all")


def load_reader(dataroot: Path, version: str):
    """The builder's reader (one-line errors for a bad dataroot; the official split lists)."""
    from llavida_core.data.nuscenes_reader import NuScenesReader

    return NuScenesReader(dataroot, version)


def _fmt(x) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def format_report(rep: dict) -> str:
    lines = [
        f"detections: {rep['detections_file']}",
        (f"dataset:    {rep['version']} split {rep['split']}: {rep['samples']} samples, {rep['covered']} in "
         f"the file, {rep['missing']} missing, {rep['extra_samples']} other samples in the file"),
    ]
    lines += [f"  missing: {t}" for t in rep["missing_tokens"][:10]]
    if rep["missing"] > 10:
        lines.append(f"  ... and {rep['missing'] - 10} more")
    lines.append("score histogram (all detections of the covered samples):")
    peak = max(rep["score_histogram"].values(), default=0) or 1
    for bin_, n in rep["score_histogram"].items():
        lines.append(f"  {bin_}  {n:>7d}  {'#' * round(40 * n / peak)}")
    lines.append(f"precision {_fmt(rep['precision'])}  recall {_fmt(rep['recall'])}  "
                 f"(same class, centre within {rep['match_radius_m']:g} m, score >= {rep['min_score']:g}; "
                 f"{rep['true_positives']} matched of {rep['detections']} detections and "
                 f"{rep['gt_objects']} GT objects)")
    return "\n".join(lines)


def check_command(
    detections: Annotated[Path, typer.Option("--detections", help="nuScenes detection-submission JSON.")],
    dataroot: Annotated[Path, typer.Option("--dataroot", help="nuScenes dataroot.")],
    version: Annotated[str, typer.Option("--version", help="nuScenes version.")] = "v1.0-mini",
    split: Annotated[str, typer.Option("--split", help="train | val | all: the samples the file must "
                                                        "cover.")] = "val",
    min_score: Annotated[float, typer.Option(
        "--min-score", help="Detections below this score are left out of precision/recall (the "
                            "bevformer provider's default threshold).")] = DEFAULT_SCORE_THRESHOLD,
    allow_missing: Annotated[bool, typer.Option(
        "--allow-missing", help="Count samples missing from the file instead of failing.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Machine-readable output.")] = False,
):
    """Coverage, score histogram and precision/recall against GT at 2 m of a detection file."""
    from llavida_core.detections import load_submission
    from llavida_core.io import dumps
    from llavida_core.perception_check import check_report

    if split not in SPLITS:
        raise UserError(f"--split must be one of {', '.join(SPLITS)}, got {split!r}")
    if not math.isfinite(min_score):  # click reads "nan" as a float; the JSON report would hold NaN
        raise UserError(f"--min-score must be a finite number, got {min_score}")
    submission = load_submission(detections)
    rep = check_report(load_reader(dataroot, version), submission, split, allow_missing=allow_missing,
                       min_score=min_score)
    typer.echo(dumps(rep, indent=2) if as_json else format_report(rep))


def register(app: typer.Typer) -> None:
    perception = typer.Typer(help="Perception providers and detection files.", no_args_is_help=True)
    app.add_typer(perception, name="perception")
    perception.command("check")(check_command)
