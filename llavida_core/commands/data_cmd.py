"""`llavida build-dataset`, `llavida export-gt`, `llavida export-llava` (NuScenes-TP, docs/data-format.md)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from llavida_core.errors import UserError


def _load_thresholds(path: Path | None):
    from llavida_core.data.meta_actions import MetaActionConfig

    if path is None:
        return MetaActionConfig()
    import yaml
    from pydantic import ValidationError

    if not path.is_file():
        raise UserError(f"--thresholds file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
        return MetaActionConfig(**data)
    except yaml.YAMLError as err:
        raise UserError(f"{path}: not valid YAML/JSON ({str(err).splitlines()[0]})") from None
    except (TypeError, ValidationError) as err:
        first = err.errors()[0] if isinstance(err, ValidationError) else {"loc": ("?",), "msg": str(err)}
        raise UserError(f"{path}: field {'.'.join(map(str, first['loc']))}: {first['msg']}") from None


def build_dataset_command(
    ctx: typer.Context,
    dataroot: Path = typer.Option(..., "--dataroot", help="nuScenes root (holds VERSION/ and samples/)."),  # noqa: B008
    version: str = typer.Option("v1.0-trainval", "--version", help="v1.0-mini | v1.0-trainval"),
    output: Path = typer.Option(..., "--output", help="Dataset directory to write (DS)."),  # noqa: B008
    split: str = typer.Option("all", "--split", help="train | val | all"),
    layout: str = typer.Option("paper", "--layout", help="Prompt layout: paper | schema_first | system"),
    views: str = typer.Option("all", "--views", help="Cameras in the prompt: all | front"),
    direct_ratio: float = typer.Option(0.0, "--direct-ratio", help="Share of direct-output samples (0..1)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the per-sample direct-output choice."),
    prompt_variant: str = typer.Option("default", "--prompt-variant", help="default | paper_verbatim"),
    no_ego: bool = typer.Option(False, "--no-ego", help="Ablation: no ego state in the prompt."),
    no_objects: bool = typer.Option(False, "--no-objects", help="Ablation: no key objects in the prompt."),
    no_motion: bool = typer.Option(False, "--no-motion", help="Ablation: no <prediction> object forecasts."),
    no_reasoning: bool = typer.Option(False, "--no-reasoning", help="Ablation: no <think> reasoning."),
    no_meta_action: bool = typer.Option(False, "--no-meta-action", help="Ablation: no meta-action list."),
    object_history: bool = typer.Option(False, "--object-history", help="Add objects' 2 s histories to the prompt."),
    answer_format: str = typer.Option("canonical", "--answer-format",
                                      help="canonical (the paper's) | compact | cm_fixed (opt-in '### traj-cm:' lines)."),
    history_format: str = typer.Option("waypoints", "--history-format",
                                       help="waypoints (the paper's) | cm_steps | cm_fixed (opt-in ego history as cm steps)."),
    instruction: str = typer.Option("paper", "--instruction",
                                    help="paper (appendix B's task text) | brief (opt-in one-sentence task)."),
    perception: str = typer.Option("gt", "--perception", help="Perception provider (gt, or NAME:SOURCE)."),
    detections: Path = typer.Option(None, "--detections",  # noqa: B008
                                    help="Detection-submission JSON (results_nusc.json) for --perception bevformer."),
    perception_allow_missing: bool = typer.Option(False, "--perception-allow-missing",
                                                  help="Samples missing from the detections have no objects."),
    score_threshold: float = typer.Option(None, "--score-threshold", help="Detections below this score are dropped."),
    l0: float = typer.Option(None, "--l0", help="Key-object radius at standstill, metres (L(v) = L0 + kappa |v|)."),
    kappa: float = typer.Option(None, "--kappa", help="Key-object radius growth, seconds."),
    max_objects: int = typer.Option(None, "--max-objects", help="At most this many key objects (nearest first)."),
    thresholds: Path = typer.Option(None, "--thresholds", help="YAML/JSON of meta-action thresholds."),  # noqa: B008
    annotator: str = typer.Option("template", "--annotator", help="Reasoning annotator: template | openai"),
    model: str = typer.Option("gpt-4o", "--model", help="openai annotator: model name."),
    base_url: str = typer.Option("https://api.openai.com/v1", "--base-url", help="openai: API base URL."),
    rpm: float = typer.Option(60.0, "--rpm", help="openai: requests per minute (0 = unlimited)."),
    max_retries: int = typer.Option(5, "--max-retries", help="openai: retries on 429 / 5xx."),
    cache_dir: Path = typer.Option(None, "--cache-dir", help="openai: response cache (default DS/.cache/annotator)."),  # noqa: B008
    on_rejected: str = typer.Option("drop", "--on-rejected", help="drop | direct | keep (rejected traces)."),
    keep_incomplete_train: bool = typer.Option(False, "--keep-incomplete-train",
                                               help="Keep train keyframes whose 3 s future is cut by the scene end."),
    no_check_images: bool = typer.Option(False, "--no-check-images", help="Do not check that images exist."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a build made with other options."),
    workers: int = typer.Option(1, "--workers", help="Build scenes in this many processes (same output)."),
):
    """Build NuScenes-TP records, metadata and evaluation GT from a nuScenes dataroot."""
    from pydantic import ValidationError

    from llavida_core.cli import get_registry
    from llavida_core.data.builder import BuildOptions, build_dataset
    from llavida_core.data.reasoning import OpenAIOptions
    from llavida_core.prompts import Ablations

    if detections is not None:
        if ":" in perception:
            raise UserError("give the detections file either as --perception NAME:FILE or with --detections, not both")
        perception = f"{perception}:{detections.resolve()}"
    perception_options = {}
    if perception_allow_missing:
        perception_options["allow_missing"] = True
    if score_threshold is not None:
        perception_options["score_threshold"] = score_threshold
    fields = {
        "perception_options": perception_options,
        "layout": layout, "views": views, "direct_ratio": direct_ratio, "seed": seed,
        "prompt_variant": prompt_variant,
        "ablations": Ablations(ego=not no_ego, objects=not no_objects, motion=not no_motion,
                               reasoning=not no_reasoning, meta_action=not no_meta_action),
        "object_history": object_history, "answer_format": answer_format, "history_format": history_format,
        "instruction": instruction,
        "perception": perception, "max_objects": max_objects,
        "thresholds": _load_thresholds(thresholds), "annotator": annotator, "on_rejected": on_rejected,
        "drop_incomplete_train": not keep_incomplete_train, "check_images": not no_check_images}
    if l0 is not None:
        fields["l0"] = l0
    if kappa is not None:
        fields["kappa"] = kappa
    try:
        fields["openai"] = OpenAIOptions(model=model, base_url=base_url, requests_per_minute=rpm,
                                         max_retries=max_retries, cache_dir=str(cache_dir) if cache_dir else None)
        options = BuildOptions(**fields)
    except ValidationError as err:
        first = err.errors()[0]
        raise UserError(f"option {'.'.join(map(str, first['loc']))}: {first['msg']}") from None
    summary = build_dataset(dataroot, version, output, split=split, options=options, overwrite=overwrite,
                            registry=get_registry(ctx), workers=workers)
    print(json.dumps(summary, indent=2))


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
