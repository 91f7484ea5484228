"""``llavida train``: build -> SFT -> pairs -> TPO (or GRPO) -> eval in one resumable run directory."""

from __future__ import annotations

from pathlib import Path

import typer

from llavida_core.commands.config_cmd import PROFILE_HELP
from llavida_core.errors import UserError


def _default_output(backbone: str, preset: str | None, model: str | None, seed: int | None) -> Path:
    source = preset or Path(model.rstrip("/")).name
    return Path("runs") / (f"{backbone}-{source}" + (f"-s{seed}" if seed else ""))


def _overrides(flags: dict, dataroot, version, eval_perception, detections, report_to, sets) -> dict:
    """The config layer of train's flags (``None``: not given), ``--set`` on top."""
    from llavida_core.config import deep_merge, parse_sets

    overrides: dict = dict(flags)
    data: dict = {}
    if dataroot is not None:
        data["dataroot"] = str(Path(dataroot).resolve())
    if version is not None:
        data["version"] = version
    if data:
        overrides["data"] = data
    if detections is not None and eval_perception is None:
        raise UserError("--detections goes with --eval-perception NAME")
    if eval_perception is not None:
        if detections is not None and not detections.is_file():
            raise UserError(f"--detections not found: {detections}")
        source = f"{eval_perception}:{detections.resolve()}" if detections is not None else eval_perception
        overrides["eval"] = {"perception": source}
    if report_to is not None:
        loggers = [] if report_to.strip() == "none" else [n.strip() for n in report_to.split(",") if n.strip()]
        overrides["sft"] = {"report_to": loggers}
        overrides["tpo"] = {"report_to": loggers}
        overrides["grpo"] = {"report_to": loggers}
    return deep_merge({k: v for k, v in overrides.items() if v is not None}, parse_sets(sets))


def train_command(
    ctx: typer.Context,
    backbone: str = typer.Option(None, "--backbone", help="Backbone plugin name (see `llavida plugins list`)."),
    preset: str = typer.Option(None, "--preset", help="Build a preset model in code: test | tiny "
                               "(tiny selects the demo recipe profile)."),
    model: str = typer.Option(None, "--model", help="Start from this model directory or hub id "
                              "(the paper's recipe values)."),
    dataroot: str = typer.Option(None, "--dataroot", help="nuScenes root; without it the built-in "
                                 "synthetic data is generated."),
    version: str = typer.Option(None, "--version", help="nuScenes version, e.g. v1.0-mini / v1.0-trainval."),
    config: Path = typer.Option(None, "--config", help="A run config YAML merged over the profile."),  # noqa: B008
    output: Path = typer.Option(None, "--output",  # noqa: B008
                                help="Run directory (default runs/<backbone>-<source>)."),
    stages: str = typer.Option(None, "--stages", help="Comma-separated subset of build,sft,pairs,tpo,grpo,eval "
                              "(default build,sft,pairs,tpo,eval; online RL: build,sft,grpo,eval)."),
    seed: int = typer.Option(None, "--seed", help="Seed of model init, sampling and training order."),
    seeds: str = typer.Option(None, "--seeds", help="Several seeds, e.g. 0,1,2: one run directory per "
                              "seed (OUT/seed-K), then OUT/seeds_report.md with seed-aware intervals."),
    profile: str = typer.Option(None, "--profile", help=PROFILE_HELP),
    eval_perception: str = typer.Option(None, "--eval-perception", help="Perception of the evaluated "
                                        "prompts, e.g. bevformer (training stays on gt)."),
    detections: Path = typer.Option(None, "--detections",  # noqa: B008
                                    help="Detection-submission JSON for --eval-perception bevformer."),
    report_to: str = typer.Option(None, "--report-to", help="Loggers of SFT, TPO and GRPO, comma-"
                                  "separated: tensorboard, wandb, mlflow, ... or none (sets <stage>.report_to)."),
    sets: list[str] = typer.Option(None, "--set", help="KEY=VALUE over the resolved config (dotted key, YAML "  # noqa: B008
                                   "value; repeatable), e.g. --set data.options.prompt.views=front."),
):
    """Run the LLaViDA recipe: dataset, SFT, TPO pairs, TPO (or GRPO), evaluation with baselines."""
    from llavida_core.cli import get_registry
    from llavida_core.config import resolve
    from llavida_core.training.pipeline import is_main, parse_stages
    from llavida_core.training.seeds import parse_seeds, run_seeds
    from llavida_core.training.stages import check_run, run_recipe

    if preset is not None and model is not None:
        raise UserError("give either --preset or --model, not both")
    seed_list = parse_seeds(seeds)
    if seed_list is not None and seed is not None:
        raise UserError("give either --seed or --seeds, not both")
    names = parse_stages(stages)
    if preset is not None and preset not in ("test", "tiny"):
        raise UserError(f"--preset must be test or tiny, not {preset!r}")
    overrides = _overrides(dict(backbone=backbone, preset=preset, model=model, seed=seed), dataroot, version,
                           eval_perception, detections, report_to, sets)
    cfg = resolve(file=config, overrides=overrides, profile=profile)
    registry = get_registry(ctx)
    check_run(cfg, registry)
    if seed_list is not None:
        out = output or _default_output(cfg.backbone, cfg.preset, cfg.model, None).with_name(
            _default_output(cfg.backbone, cfg.preset, cfg.model, None).name + "-seeds")
        run_seeds(out, cfg, registry, names, seed_list)
        return
    run_dir = output or _default_output(cfg.backbone, cfg.preset, cfg.model, cfg.seed)
    run_recipe(run_dir, cfg, registry, names)
    if is_main():  # one summary under torchrun
        print_summary(run_dir)


def register(app: typer.Typer) -> None:
    app.command("train")(train_command)


def print_summary(run_dir: Path) -> None:
    """What the run ends with on stdout: the numbers of ``RUN/eval/report.json`` (when eval has run)."""
    from llavida_core.io import read_json
    from llavida_core.summary import run_summary
    from llavida_core.training.eval_stage import TITLES

    report = Path(run_dir) / "eval" / "report.json"
    if not report.is_file():
        typer.echo(f"no evaluation yet in {run_dir} (the eval stage writes {report})")
        return
    for line in run_summary(read_json(report, "train report"), report.with_suffix(".md"), TITLES):
        typer.echo(line)
