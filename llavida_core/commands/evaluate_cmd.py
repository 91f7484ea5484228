"""`llavida evaluate`, `llavida baseline` and `llavida bench evaluator` (planning metrics, docs/metrics.md)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from llavida_core.commands.bench_cmd import add_bench_command
from llavida_core.errors import UserError


def _parse_compare(items: list[str]) -> dict[str, dict]:
    from llavida_core.io import read_json

    out = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise UserError(f"--compare expects NAME=OUT.json, got {item!r}")
        out[name] = read_json(path, "--compare file")
    return out


def evaluate_command(
    predictions: Annotated[
        Path, typer.Option("--predictions", help="JSON {token: [[x, y]]*6}, JSONL, or a pickle.")
    ],
    gt_dir: Annotated[
        Path, typer.Option("--gt-dir", help="The dataset directory (llavida) or the pickles' folder.")
    ],
    gt_format: Annotated[str, typer.Option("--gt-format", help="llavida | agentdriver")] = "llavida",
    split: Annotated[
        str, typer.Option("--split", help="Split of DS/gt/<split>.npz (llavida format).")
    ] = "val",
    protocol: Annotated[
        list[str] | None, typer.Option("--protocol", help="stp3 and/or uniad (repeatable; default both).")
    ] = None,
    allow_missing: Annotated[
        bool, typer.Option("--allow-missing", help="Score covered tokens only.")
    ] = False,
    output: Annotated[
        Path | None, typer.Option("--output", help="Write OUT.json here (else print it).")
    ] = None,
    report: Annotated[
        Path | None, typer.Option("--report", help="Write report.md and plots into this folder.")
    ] = None,
    dataset: Annotated[
        Path | None, typer.Option("--dataset", help="Dataset dir, to draw on the front camera image.")
    ] = None,
    compare: Annotated[
        list[str] | None, typer.Option("--compare", help="NAME=OUT.json of another run for Table 1.")
    ] = None,
    name: Annotated[
        str, typer.Option("--name", help="Row name of these predictions in the report.")
    ] = "model",
):
    """Score predictions under the ST-P3 and UniAD protocols (docs/metrics.md)."""
    from llavida_core.evaluation import load_gt, load_predictions, run_evaluation, write_report
    from llavida_core.evaluation.metrics import PROTOCOLS
    from llavida_core.io import write_json

    protocols = tuple(protocol or ()) or PROTOCOLS
    for p in protocols:
        if p not in PROTOCOLS:
            raise UserError(f"unknown protocol {p!r}; known: {', '.join(PROTOCOLS)}")
    others = _parse_compare(compare or [])
    preds = load_predictions(predictions)
    gt = load_gt(gt_dir, gt_format, split, protocols)
    evaluation = run_evaluation(preds, gt, protocols, allow_missing)
    out = evaluation.out
    cov = out["coverage"]
    if not cov["complete"]:
        print(
            f"warning: incomplete: {cov['missing']} missing, {cov['unparsed']} unparsed of {len(gt)} GT tokens",
            file=sys.stderr,
        )
        for token, reason in list(evaluation.unparsed_reasons.items())[:5]:
            print(f"  unparsed {token}: {reason}", file=sys.stderr)
    if output is not None:
        write_json(output, out)
    else:
        typer.echo(json.dumps(out, indent=2))
    if report is not None:
        write_report(out, report, evaluation, gt, dataset, split, others, name)


def baseline_command(
    kind: Annotated[str, typer.Option("--kind", help="constant-velocity | constant-velocity-yaw | ego-mlp")],
    dataset: Annotated[
        Path, typer.Option("--dataset", help="Dataset directory (reads DS/records/<split>/).")
    ],
    output: Annotated[Path, typer.Option("--output", help="Predictions JSON {token: [[x, y]]*6}.")],
    split: Annotated[str, typer.Option("--split")] = "val",
    seed: Annotated[int, typer.Option("--seed", help="ego-mlp initialisation and batch order.")] = 0,
):
    """Write baseline predictions that `llavida evaluate` reads."""
    from llavida_core.evaluation.baselines import run_baseline
    from llavida_core.io import write_json

    preds = run_baseline(kind, dataset, split, seed=seed)
    write_json(output, preds, indent=None)
    print(f"{kind}: {len(preds)} predictions -> {output}", file=sys.stderr)


def bench_evaluator_command(
    samples: Annotated[int, typer.Option("--samples", min=1, help="Random samples to generate.")] = 6019,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    skip_loop: Annotated[
        bool, typer.Option("--skip-loop", help="Do not run the per-sample reference.")
    ] = False,
):
    """Time the vectorised evaluator (both protocols) and check it against the per-sample loop."""
    from llavida_core.evaluation.bench import bench_evaluator

    result = bench_evaluator(samples, seed=seed, loop=not skip_loop)
    if as_json:
        typer.echo(json.dumps(result))
    else:
        for key, value in result.items():
            typer.echo(f"{key}: {value}")
    if result["identical"] is False:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    app.command("evaluate")(evaluate_command)
    app.command("baseline")(baseline_command)
    add_bench_command("evaluator", bench_evaluator_command)
