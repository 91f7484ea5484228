"""``llavida compare`` (backbones, paper Table 4) and ``llavida ablate`` (dataset ablations, Table 2)."""

from __future__ import annotations

from pathlib import Path

import typer

from llavida_core.commands.config_cmd import PROFILE_HELP

# Help texts wrap at spaces only: a long comma-joined list was cut with "…" at 80 columns.
STAGES_HELP = "Comma-separated, e.g. sft,eval: any of build, sft, pairs, tpo, grpo, eval."


def _seeds(text: str | None, seed: int | None) -> list[int] | None:
    from llavida_core.errors import UserError
    from llavida_core.training.seeds import parse_seeds

    seeds = parse_seeds(text)
    if seeds is not None and seed is not None:
        raise UserError("give either --seed or --seeds, not both")
    return seeds


def _reseeded(specs, seed: int):
    """The same runs with another run seed (model init, sampling, training order; not the data's)."""
    from llavida_core.experiments import RunSpec

    return [RunSpec(s.name, s.config.model_copy(update={"seed": seed})) for s in specs]


def compare_command(
    ctx: typer.Context,
    output: Path = typer.Option(..., "--output", help="Experiment directory: runs/<backbone>/, data/, "  # noqa: B008
                                "comparison.json/.md/.png."),
    backbones: str = typer.Option(None, "--backbones", help="Comma-separated backbone names, e.g. "
                                  "qwen25vl,internvl (default: Table 4's llava_next, qwen25vl and internvl, "
                                  "or the names of --models)."),
    preset: str = typer.Option(None, "--preset", help="Preset models built in code: test | tiny "
                               "(tiny selects the demo recipe profile)."),
    models: list[str] = typer.Option(None, "--models", help="Real checkpoints, NAME=PATH (comma-separated "  # noqa: B008
                                     "or repeated); the paper's recipe values."),
    stages: str = typer.Option(None, "--stages", help=STAGES_HELP),
    objectives: str = typer.Option(None, "--objectives", help="Comma-separated RL objectives, tpo and/or "
                                   "grpo: one row per backbone and objective, all from the same SFT model."),
    config: Path = typer.Option(None, "--config", help="A run config YAML merged over the profile, "  # noqa: B008
                                "for every run."),
    dataroot: str = typer.Option(None, "--dataroot", help="nuScenes root; without it the built-in "
                                 "synthetic data is generated (once, shared)."),
    version: str = typer.Option(None, "--version", help="nuScenes version, e.g. v1.0-mini."),
    seed: int = typer.Option(None, "--seed", help="Seed of data synthesis, model init, sampling."),
    seeds: str = typer.Option(None, "--seeds", help="Several run seeds, e.g. 0,1,2: the experiment once per "
                              "seed (OUT/seed-K, data shared), then intervals over the seeds."),
    profile: str = typer.Option(None, "--profile", help=PROFILE_HELP),
    latency_samples: int = typer.Option(8, "--latency-samples", min=0,
                                        help="Val samples timed one at a time for latency_ms (0: skip)."),
):
    """Run the same data and recipe on each backbone; write a Table 4 style comparison."""
    from llavida_core.cli import get_registry
    from llavida_core.experiments import compare as run_compare
    from llavida_core.experiments import compare_specs, data_override, objective_stages, parse_models
    from llavida_core.experiments_intervals import over_seeds
    from llavida_core.training.pipeline import parse_stages

    chosen, names = objective_stages(objectives, stages)
    names = names or parse_stages(stages)
    registry = get_registry(ctx)
    specs = compare_specs(registry, backbones=backbones, preset=preset, models=parse_models(models),
                          seed=seed, data=data_override(dataroot, version), config_file=config,
                          profile=profile)
    seed_list = _seeds(seeds, seed)
    if seed_list is None:
        run_compare(output, specs, registry, names, latency_samples=latency_samples, objectives=chosen)
        print(f"comparison: {output / 'comparison.md'}")
        return

    def one(out: Path, k: int):
        return run_compare(out, _reseeded(specs, k), registry, names, latency_samples=latency_samples,
                           objectives=chosen)

    over_seeds(output, seed_list, one, kind="compare", objectives=bool(chosen))
    print(f"comparison over seeds: {output / 'comparison_seeds.md'}")


def ablate_command(
    ctx: typer.Context,
    output: Path = typer.Option(..., "--output", help="Experiment directory: runs/<ablation>/, data/, "  # noqa: B008
                                "ablation.json/.md/.png."),
    backbone: str = typer.Option(None, "--backbone", help="Backbone plugin name."),
    preset: str = typer.Option(None, "--preset", help="Preset model built in code: test | tiny."),
    model: str = typer.Option(None, "--model", help="A real checkpoint (directory or hub id)."),
    ablations: str = typer.Option(None, "--ablations", help="Comma-separated, e.g. full,no_ego: any of "
                                  "full, no_ego, no_objects, no_motion, no_reasoning, no_meta_action "
                                  "(default: all)."),
    stages: str = typer.Option(None, "--stages", help=STAGES_HELP),
    config: Path = typer.Option(None, "--config", help="A run config YAML merged over the profile, "  # noqa: B008
                                "for every run."),
    dataroot: str = typer.Option(None, "--dataroot", help="nuScenes root; without it the built-in "
                                 "synthetic data is generated (once, shared)."),
    version: str = typer.Option(None, "--version", help="nuScenes version, e.g. v1.0-mini."),
    seed: int = typer.Option(None, "--seed", help="Seed of data synthesis, model init, sampling."),
    seeds: str = typer.Option(None, "--seeds", help="Several run seeds, e.g. 0,1,2: the experiment once per "
                              "seed (OUT/seed-K, data shared), then intervals over the seeds."),
    profile: str = typer.Option(None, "--profile", help=PROFILE_HELP),
    latency_samples: int = typer.Option(8, "--latency-samples", min=0,
                                        help="Val samples timed one at a time for latency_ms (0: skip)."),
    labelers: str = typer.Option(None, "--labelers", help="Rows by meta-action labeler instead of "
                                 "--ablations, e.g. rule,model (paper Table 7)."),
    labeler_model: Path = typer.Option(None, "--labeler-model", help="The model labeler's folder "  # noqa: B008
                                       "(`llavida labeler train --output`)."),
    expert: Path = typer.Option(None, "--expert", help="Expert labels to score the labeler rows "  # noqa: B008
                                "against (default: the dataroot's expert_meta_actions.jsonl)."),
):
    """Re-train without each NuScenes-TP component (ego, objects, motion, reasoning, meta-action)."""
    from llavida_core.cli import get_registry
    from llavida_core.experiments import ablate as run_ablate
    from llavida_core.experiments import ablate_specs, data_override, parse_ablations
    from llavida_core.experiments_intervals import over_seeds
    from llavida_core.experiments_labelers import labeler_axis
    from llavida_core.training.pipeline import parse_stages

    names = parse_stages(stages)
    registry = get_registry(ctx)
    overrides = labeler_axis(registry, labelers, labeler_model, ablations, expert)
    specs, full = ablate_specs(registry, backbone=backbone, ablations=parse_ablations(ablations),
                               preset=preset, model=model, seed=seed, data=data_override(dataroot, version),
                               config_file=config, profile=profile, overrides=overrides)
    axis = {"labelers": overrides is not None, "expert": expert}
    seed_list = _seeds(seeds, seed)
    if seed_list is None:
        run_ablate(output, specs, full, registry, names, latency_samples=latency_samples, **axis)
        print(f"ablation: {output / 'ablation.md'}")
        return

    def one(out: Path, k: int):
        return run_ablate(out, _reseeded(specs, k), full.model_copy(update={"seed": k}), registry, names,
                          latency_samples=latency_samples, **axis)

    over_seeds(output, seed_list, one, kind="ablate")
    print(f"ablation over seeds: {output / 'ablation_seeds.md'}")


def register(app: typer.Typer) -> None:
    app.command("compare")(compare_command)
    app.command("ablate")(ablate_command)
