"""The train report's opening: one verdict line per stage and a plot of L2 at 1/2/3 s.

A model is scored here with every unparsed answer as standing still (six (0, 0) waypoints), so a model
cannot look good by rarely answering; the evaluator's own blocks in ``report.json`` ``stages`` cover the
parsed answers only (allow-missing). Both come from the same evaluator code.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from llavida_core.evaluation.metrics import HORIZONS

STANDSTILL = np.zeros((6, 2))
VERDICT_BASELINES = ("constant-velocity", "ego-mlp")
PROTOCOL_NAMES = {"uniad": "UniAD", "stp3": "ST-P3"}


def standstill_evaluation(parsed: dict, gt):
    """The evaluator's :class:`Evaluation` of ``parsed`` (token -> ParsedAnswer) with unparsed answers as
    standing still; its ``out`` carries ``parse_rate``."""
    from llavida_core.evaluation.evaluator import run_evaluation

    preds = {t: (p.trajectory if p.ok else STANDSTILL) for t, p in parsed.items()}
    evaluation = run_evaluation(preds, gt, allow_missing=True)
    evaluation.out["parse_rate"] = sum(p.ok for p in parsed.values()) / len(parsed) if parsed else 0.0
    return evaluation


def standstill_out(parsed: dict, gt) -> dict:
    """The OUT of :func:`standstill_evaluation`."""
    return standstill_evaluation(parsed, gt).out


def _avg(out: dict | None, protocol: str) -> float | None:
    block = (out or {}).get(protocol)
    return None if not block else float(block["l2"]["avg"])


def _m(v: float | None) -> str:
    return "—" if v is None else f"{v:.2f}"


def verdict_lines(scored: dict[str, dict], baselines: dict[str, dict], titles: dict[str, str]) -> list[str]:
    """One markdown line per scored stage: avg L2 (UniAD / ST-P3) against constant velocity and ego-MLP."""
    cv, mlp = baselines.get("constant-velocity"), baselines.get("ego-mlp")
    lines = []
    for stage, out in scored.items():
        ours = [_avg(out, p) for p in ("uniad", "stp3")]
        line = (f"- **{titles.get(stage, stage)}**: avg L2 {_m(ours[0])} m UniAD / {_m(ours[1])} m ST-P3, "
                f"{100 * out.get('parse_rate', 0):.0f} % of answers parse")
        if cv is not None:
            ref = [_avg(cv, p) for p in ("uniad", "stp3")]
            beats = [o is not None and r is not None and o < r for o, r in zip(ours, ref)]
            word = ("beats" if all(beats) else "does not beat" if not any(beats)
                    else "beats (UniAD only)" if beats[0] else "beats (ST-P3 only)")
            line += f" — {word} constant velocity ({_m(ref[0])} / {_m(ref[1])} m)"
        if mlp is not None:
            line += f"; ego-MLP {_m(_avg(mlp, 'uniad'))} / {_m(_avg(mlp, 'stp3'))} m"
        lines.append(line + ".")
    return lines


def plot_l2(scored: dict[str, dict], baselines: dict[str, dict], titles: dict[str, str], path: Path) -> None:
    """L2 at 1/2/3 s per method, one panel per protocol (stages solid, baselines dashed)."""
    from llavida_core.evaluation.report import pyplot, save_png

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=False)
    x = np.arange(1, len(HORIZONS) + 1)
    runs = [(titles.get(s, s), o, "-o") for s, o in scored.items()]
    runs += [(k, o, "--s") for k, o in baselines.items()]
    for ax, protocol in zip(axes, ("uniad", "stp3")):
        for name, out, style in runs:
            block = out.get(protocol)
            if block:
                ax.plot(x, [block["l2"][h] for h in HORIZONS], style, label=name)
        ax.set_xticks(x, HORIZONS)
        ax.set_xlabel("horizon")
        ax.set_ylabel("L2 (m)")
        ax.set_ylim(bottom=0)
        ax.set_title(PROTOCOL_NAMES[protocol])
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("L2 per horizon (unparsed answers scored as standing still)")
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)
