"""`llavida perception check`: coverage, score histogram and precision / recall of a detection file."""

from __future__ import annotations

import json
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


def split_sample_tokens(reader, split: str) -> list[str]:
    """Keyframe tokens of a split as the dataset builder splits scenes (scenes by name, samples in time order)."""
    from llavida_core.detections import scene_sample_tokens

    splits = reader.scene_splits()
    scenes = splits["train"] + splits["val"] if split == "all" else splits[split]
    scenes = sorted(scenes, key=lambda s: s["name"])
    return [tok for s in scenes for tok in scene_sample_tokens(reader.nusc, s["token"])]


def gt_boxes(nusc, sample_tokens) -> dict[str, list]:
    """token -> [(translation_global, detection class)] of the annotations in the ten detection classes."""
    from llavida_core.detections import category_to_detection_name

    out = {}
    for token in sample_tokens:
        boxes = []
        for ann_token in nusc.get("sample", token)["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            cls = category_to_detection_name(ann["category_name"])
            if cls is not None:
                boxes.append((ann["translation"], cls))
        out[token] = boxes
    return out


def check_report(reader, submission, split: str, *, allow_missing: bool, min_score: float) -> dict:
    """Everything `perception check` prints; a missing sample is an error unless ``allow_missing``."""
    import numpy as np

    from llavida_core import detections as D

    nusc = reader.nusc
    D.check_tokens(submission, (s["token"] for s in nusc.sample))
    tokens = split_sample_tokens(reader, split)
    missing = D.missing_samples(submission, tokens)
    if missing and not allow_missing:
        raise UserError(f"{submission.path}: sample {missing[0]!r} of split {split} is missing from the file "
                        f"({len(missing)} missing in all); pass --allow-missing to count them instead")
    covered = [t for t in tokens if t in submission]
    scores = [d.detection_score for t in covered for d in submission.results[t]]
    pr = D.precision_recall(submission, gt_boxes(nusc, covered), covered, min_score=min_score)
    return {
        "detections_file": str(submission.path),
        "version": reader.version,
        "split": split,
        "samples": len(tokens),
        "covered": len(covered),
        "missing": len(missing),
        "missing_tokens": missing,
        "extra_samples": len(set(submission.results) - set(tokens)),
        "score_histogram": D.score_histogram(np.asarray(scores, dtype=np.float64)),
        "min_score": min_score,
        "precision": pr["precision"],
        "recall": pr["recall"],
        "true_positives": pr["true_positives"],
        "detections": pr["detections"],
        "gt_objects": pr["gt_objects"],
        "match_radius_m": D.MATCH_RADIUS_M,
    }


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


def register(app: typer.Typer) -> None:
    perception = typer.Typer(help="Perception providers and detection files.", no_args_is_help=True)
    app.add_typer(perception, name="perception")

    @perception.command("check")
    def check(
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

        if split not in SPLITS:
            raise UserError(f"--split must be one of {', '.join(SPLITS)}, got {split!r}")
        submission = load_submission(detections)
        rep = check_report(load_reader(dataroot, version), submission, split, allow_missing=allow_missing,
                           min_score=min_score)
        typer.echo(json.dumps(rep, indent=2) if as_json else format_report(rep))
