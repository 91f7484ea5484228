"""`llavida evaluate`, `llavida baseline` and `llavida bench evaluator` (planning metrics, docs/metrics.md)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from llavida_core.errors import UserError


def _parse_compare(items: list[str], own: str) -> dict[str, dict]:
    """``--compare NAME=OUT.json`` items; each row name once (a repeated one would silently replace a row)."""
    from llavida_core.io import read_json

    if not own.strip():
        raise UserError("--name must not be empty")
    out = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name.strip() or not path:
            raise UserError(f"--compare expects NAME=OUT.json, got {item!r}")
        if name in out or name == own:
            raise UserError(f"--compare {name!r}: row name given twice (--name is {own!r})")
        out[name] = read_json(path, "--compare file")
    return out


REPORT_FILES = ("report.md", "horizons.png", "worst_bev.png", "worst_front.png")


def _check_outputs(output: Path | None, report: Path | None, inputs: list) -> None:
    """``--output`` and ``--report`` can be written and are none of the inputs, before the evaluation."""
    from llavida_core.paths import check_output_dir, check_output_file

    if output is not None:
        from llavida_core.evaluation.comparisons import per_sample_path

        check_output_file(output, inputs=inputs)
        check_output_file(per_sample_path(output), inputs=inputs)
    if report is not None:
        check_output_dir(report, "--report", inputs=inputs, files=REPORT_FILES)


def _protocols(given: list[str] | None) -> tuple[str, ...]:
    """--protocol (repeatable), checked; none given: both."""
    from llavida_core.evaluation.metrics import PROTOCOLS

    protocols = tuple(given or ()) or PROTOCOLS
    for p in protocols:
        if p not in PROTOCOLS:
            raise UserError(f"unknown protocol {p!r}; known: {', '.join(PROTOCOLS)}")
    return protocols


def _warn_incomplete(evaluation, total: int) -> None:
    """On stderr: how many GT tokens are missing or unparsed, and the first five reasons."""
    cov = evaluation.out["coverage"]
    if not cov["complete"]:
        print(f"warning: incomplete: {cov['missing']} missing, {cov['unparsed']} unparsed of {total} GT tokens",
              file=sys.stderr)
        for token, reason in list(evaluation.unparsed_reasons.items())[:5]:
            print(f"  unparsed {token}: {reason}", file=sys.stderr)


def _print_summary(out: dict, name: str, baselines, total: int, others, output, report) -> None:
    from llavida_core.summary import evaluate_summary

    for line in evaluate_summary(out, name, baselines, total=total, others=others, output=output, report=report):
        typer.echo(line)


def evaluate_command(
    predictions: Annotated[
        Path, typer.Option("--predictions", help="JSON {token: six (x, y) waypoints}, JSONL, or a "
                                                  "pickle.")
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
        Path | None, typer.Option("--output", help="Write OUT.json here, its per-sample scores beside it "
                                  "(OUT.per_sample.npz).")
    ] = None,
    report: Annotated[
        Path | None, typer.Option("--report", help="Write report.md and plots into this folder.")
    ] = None,
    dataset: Annotated[
        Path | None, typer.Option("--dataset", help="Dataset dir, to draw on the front camera image.")
    ] = None,
    compare: Annotated[
        list[str] | None, typer.Option("--compare", help="NAME=OUT.json of another run: a row of Table 1, and "
                                       "a paired interval when OUT.per_sample.npz lies beside it.")
    ] = None,
    name: Annotated[
        str, typer.Option("--name", help="Row name of these predictions in the report.")
    ] = "model",
    as_json: Annotated[
        bool, typer.Option("--json", help="Print OUT.json on stdout instead of the summary.")
    ] = False,
):
    """Score predictions under the ST-P3 and UniAD protocols (docs/metrics.md); ends with a summary (avg L2,
    parse rate, constant velocity on the same samples) unless --json."""
    from llavida_core.evaluation import load_gt, load_predictions, run_evaluation, write_report
    from llavida_core.io import dumps, write_json
    from llavida_core.paths import dataset_inputs

    protocols = _protocols(protocol)
    others = _parse_compare(compare or [], name)
    gt_inputs = dataset_inputs(gt_dir) if gt_format == "llavida" and gt_dir.is_dir() else [gt_dir]
    _check_outputs(output, report, [predictions, *gt_inputs, *dataset_inputs(dataset),
                                    *(item.partition("=")[2] for item in compare or [])])
    gt = load_gt(gt_dir, gt_format, split, protocols)
    preds = load_predictions(predictions, gt.tokens)  # entries of other tokens are counted, not kept
    evaluation = run_evaluation(preds, gt, protocols, allow_missing)
    out = evaluation.out
    _warn_incomplete(evaluation, len(gt))
    paired = _pair_with_others(evaluation, gt, output, name, compare or [])
    if output is not None:
        write_json(output, out)
    if report is not None:
        write_report(out, report, evaluation, gt, dataset, split, others, name)
    for line in paired:  # on stderr with --json, so stdout stays one JSON document
        print(line, file=sys.stderr if as_json else sys.stdout)
    if as_json:
        typer.echo(dumps(out, indent=2))
        return
    baselines = _baselines_to_beat(gt_dir if gt_format == "llavida" else None, split, gt, evaluation, protocols)
    _print_summary(out, name, baselines, len(gt), others, output, report)


def _pair_with_others(evaluation, gt, output: Path | None, name: str, compare: list[str]) -> list[str]:
    """Keep this evaluation's per-sample scores beside ``--output`` (``OUT.per_sample.npz``) and pair it with
    each ``--compare`` OUT whose own per-sample file lies beside it, on their shared tokens: the lines to print
    (a pair that shares no token is one line, exit 2)."""
    from llavida_core.evaluation import per_sample
    from llavida_core.evaluation.comparisons import against_files, per_sample_path

    ours = per_sample.from_evaluation(evaluation, gt)
    if output is not None:
        per_sample.write(per_sample_path(output), ours)
    block, notes = against_files(ours, name, {n: p for n, _, p in (c.partition("=") for c in compare)})
    lines = [f"note: {n}" for n in notes]
    for entry in block.values():
        lines.append(f"paired on {entry['samples']} shared tokens: {entry['uniad_l2']['sentence']}"
                     if "uniad_l2" in entry else f"paired on {entry['samples']} shared tokens")
    return lines


def _baselines_to_beat(dataset: Path | None, split: str, gt, evaluation, protocols) -> dict[str, dict]:
    """Constant velocity scored on the samples the predictions were scored on (a llavida dataset's records)."""
    from llavida_core.evaluation import run_evaluation
    from llavida_core.evaluation.baselines import run_baseline

    if dataset is None or not (dataset / "records" / split).is_dir():
        return {}
    preds = run_baseline("constant-velocity", dataset, split)
    scored = {gt.tokens[i]: preds[gt.tokens[i]] for i in evaluation.gt_index if gt.tokens[i] in preds}
    if not scored:
        return {}
    return {"constant-velocity": run_evaluation(scored, gt, protocols, allow_missing=True).out}


def baseline_command(
    kind: Annotated[str, typer.Option("--kind", help="constant-velocity | constant-velocity-yaw | ego-mlp")],
    dataset: Annotated[
        Path, typer.Option("--dataset", help="Dataset directory (reads DS/records/<split>/).")
    ],
    output: Annotated[Path, typer.Option("--output", help="Predictions JSON {token: six (x, y) waypoints}.")],
    split: Annotated[str, typer.Option("--split")] = "val",
    seed: Annotated[int, typer.Option("--seed", help="ego-mlp initialisation and batch order.")] = 0,
):
    """Write baseline predictions that `llavida evaluate` reads."""
    from llavida_core.bounds import MAX_SEED, check_range
    from llavida_core.evaluation.baselines import run_baseline
    from llavida_core.io import write_json
    from llavida_core.paths import check_output_file, dataset_inputs

    check_range(seed, "--seed", 0, MAX_SEED)
    check_output_file(output, inputs=dataset_inputs(dataset))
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
    from llavida_core.bounds import MAX_SEED, check_range
    from llavida_core.evaluation.bench import MAX_BENCH_SAMPLES, bench_evaluator

    check_range(samples, "--samples", 1, MAX_BENCH_SAMPLES)
    check_range(seed, "--seed", 0, MAX_SEED)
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
