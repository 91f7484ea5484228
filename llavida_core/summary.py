"""The few lines ``llavida train`` and ``llavida evaluate`` end with: the answer, not the log or a JSON dump.

Both read the evaluator's OUT blocks (``{"uniad": {"l2": {"avg": ...}}, "stp3": ...}``): ``train`` those of
``RUN/eval/report.json`` (``standstill.<stage>``: unparsed answers scored as standing still; ``baselines``;
``comparisons``), ``evaluate`` its own OUT and the baselines it scored beside it.
"""

from __future__ import annotations

from pathlib import Path


def avg_l2(out: dict | None, protocol: str) -> float | None:
    block = (out or {}).get(protocol)
    try:
        return float(block["l2"]["avg"])
    except (TypeError, KeyError, ValueError):
        return None


def l2_text(out: dict | None) -> str:
    """``1.12 m UniAD / 0.55 m ST-P3`` (``—`` for a protocol the block lacks)."""
    parts = []
    for protocol, title in (("uniad", "UniAD"), ("stp3", "ST-P3")):
        value = avg_l2(out, protocol)
        parts.append(f"{'—' if value is None else f'{value:.2f}'} m {title}")
    return " / ".join(parts)


def baseline_lines(baselines: dict[str, dict]) -> list[str]:
    """One line per baseline: the numbers to beat."""
    return [f"to beat: {name} {l2_text(out)}" for name, out in baselines.items()]


def run_summary(report: dict, report_md: Path, titles: dict[str, str]) -> list[str]:
    """The end of ``llavida train``: avg L2 and parse rate per stage, the baselines, TPO against SFT, the
    report's path (``report``: ``RUN/eval/report.json``)."""
    samples = report.get("samples") or {}
    scope = ""
    if {"evaluated", "of"} <= set(samples):
        scope = f" on {samples['evaluated']} of {samples['of']} {samples.get('split', '')}".rstrip() + " samples"
    lines = [f"result{scope} (avg L2; unparsed answers scored as standing still):"]
    untrained = report.get("untrained") or {}
    for stage, out in (report.get("standstill") or {}).items():
        rate = out.get("parse_rate")
        parsed = "" if rate is None else f", {100 * rate:.0f} % of answers parse"
        note = f" ({untrained[stage]})" if untrained.get(stage) else ""
        lines.append(f"  {titles.get(stage, stage)}: {l2_text(out)}{parsed}{note}")
    lines += ["  " + line for line in baseline_lines(report.get("baselines") or {})]
    sentence = ((report.get("comparisons") or {}).get("tpo_vs_sft") or {}).get("uniad_l2", {}).get("sentence")
    if sentence:
        lines.append(f"  {sentence}")
    lines.append(f"report: {report_md}")
    return lines


def evaluate_summary(out: dict, name: str, baselines: dict[str, dict], *, total: int, others: dict[str, dict],
                     output: Path | None, report: Path | None) -> list[str]:
    """The end of ``llavida evaluate`` without ``--json``: the model's avg L2 on the samples it answered, how
    many those are, the baselines on the same samples, the ``--compare`` rows, where the JSON / report went."""
    cov = out.get("coverage") or {}
    scored = next((out[p]["num_samples"] for p in ("uniad", "stp3") if isinstance(out.get(p), dict)), 0)
    answered = scored + cov.get("unparsed", 0)  # the parse rate is of the answers given, not of the whole split
    lines = [f"{name}: avg L2 {l2_text(out)} on {scored} of {total} samples "
             f"({100 * scored / answered if answered else 0:.0f} % parse; {cov.get('unparsed', 0)} unparsed, "
             f"{cov.get('missing', 0)} missing)"]
    lines += baseline_lines(baselines)
    if others:
        lines.append("compare: " + "; ".join(f"{other} {l2_text(o)}" for other, o in others.items()))
    lines.append(f"output: {output}" if output is not None else "output: not written (--output OUT.json; --json prints "
                                                                "it)")
    if report is not None:
        lines.append(f"report: {Path(report) / 'report.md'}")
    return lines
