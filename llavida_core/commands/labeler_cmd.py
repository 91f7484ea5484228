"""``llavida labeler train``: the model-based meta-action labeler from expert labels (docs/data-format.md
"Meta-action labelers")."""

from __future__ import annotations

from pathlib import Path

import typer


def _default_expert(dataset: Path) -> Path:
    """The expert file beside the tables of the dataset's dataroot (where synth-nuscenes writes it)."""
    from llavida_core.data.dataset import Dataset
    from llavida_core.data.expert import EXPERT_FILE

    ds = Dataset(dataset)
    return ds.dataroot / str(ds.metadata.get("version")) / EXPERT_FILE


def train_command(
    dataset: Path = typer.Option(..., "--dataset", help="A built dataset (DS); its dataroot is read "  # noqa: B008
                                 "again for the ego kinematics."),
    expert: Path = typer.Option(None, "--expert", help="Expert labels, JSONL (default: the "  # noqa: B008
                                "expert_meta_actions.jsonl beside the tables of the dataset's dataroot)."),
    output: Path = typer.Option(..., "--output", help="Folder for model.safetensors, config.json, "  # noqa: B008
                                "accuracy.json."),
    samples: int = typer.Option(1000, "--samples", min=1, max=10**7, help="Train samples to fit on "
                                "(a seeded subset; the paper's 1,000)."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**31 - 1, help="Seed of the subset and the fit."),
    steps: int = typer.Option(1000, "--steps", min=1, max=10**6, help="Optimizer steps."),
    batch: int = typer.Option(256, "--batch", min=1, max=65536, help="Intervals per step."),
):
    """Train the model-based labeler on expert labels; print its held-out agreement beside the rule's."""
    from llavida_core.data.labeler_train import TrainSettings, report_lines, train_labeler

    expert = expert if expert is not None else _default_expert(dataset)
    result = train_labeler(dataset, expert, output, TrainSettings(samples=samples, seed=seed, steps=steps,
                                                                  batch=batch))
    for line in report_lines(result, output):
        typer.echo(line)


def register(app: typer.Typer) -> None:
    labeler = typer.Typer(help="Meta-action labelers (kind labeler).", no_args_is_help=True)
    app.add_typer(labeler, name="labeler")
    labeler.command("train")(train_command)
