"""The outputs of ``llavida compare`` / ``llavida ablate``: JSON, a markdown table (rows = backbones in Table 4's
layout, or ablations in Table 2's), and a PNG bar plot of the 3 s averages."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from llavida_core.evaluation.metrics import HORIZONS, PROTOCOLS
from llavida_core.evaluation.report import PROTOCOL_TITLES, md_code, pyplot, save_png
from llavida_core.io import write_json, write_text

# Table 2's columns (the prompt ablations), in its order.
COMPONENTS = ("ego", "objects", "motion", "reasoning", "meta_action")
COMPONENT_TITLES = {"ego": "Ego", "objects": "Obj", "motion": "Motion", "reasoning": "Reas.", "meta_action": "Meta"}

METRICS = (("l2", "L2"), ("collision", "Col."))
STAGE_TITLES = {"sft": "SFT", "tpo": "SFT+TPO", "grpo": "SFT+GRPO", None: "—"}


def _num(v, nd: int = 2) -> str:
    return "—" if v is None else f"{v:.{nd}f}"


def metric_headers() -> list[str]:
    return [f"{PROTOCOL_TITLES[p]} {title} {h}" for p in PROTOCOLS for _, title in METRICS
            for h in (*HORIZONS, "avg")]


def metric_cells(row: dict) -> list[str]:
    """L2 (m) and collision (%) at 1/2/3 s and their average, ST-P3 then UniAD (``metric_headers`` order)."""
    cells = []
    for p in PROTOCOLS:
        block = row.get(p)
        for metric, _ in METRICS:
            cells += [_num(block[metric][h]) if block else "—" for h in (*HORIZONS, "avg")]
    return cells


def _scored(row: dict) -> str:
    cov = row.get("coverage")
    if not cov:
        return "—"
    total = cov.get("scored", 0) + cov.get("unparsed", 0) + cov.get("missing", 0)
    return f"{cov.get('scored', 0)}/{total}"


def _costs(row: dict) -> list[str]:
    n = row.get("parameters")
    return [f"{n:,}" if n is not None else "—", _num(row.get("train_s"), 1), _num(row.get("latency_ms"), 1)]


def _line(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _table(head: list[str], lines: list[list[str]]) -> list[str]:
    return [_line(head), "|" + "---|" * len(head)] + [_line(c) for c in lines]


def _avg(row: dict, protocol: str, metric: str):
    block = row.get(protocol)
    return block[metric]["avg"] if block else None


def _intro(result: dict, what: str) -> list[str]:
    s = result["settings"]
    source = f"preset `{s['preset']}`" if s.get("preset") else "models " + ", ".join(
        md_code(f"{k}={v}") for k, v in (s.get("models") or {}).items())  # paths as given: any character
    lat = next((r["latency"] for r in (result.get("backbones") or result.get("ablations") or {}).values()
                if r.get("latency")), None)
    lat_text = (f"{lat['samples']} `{s['eval_split']}` samples, batch 1, mode `{lat['mode']}`, no prefix KV cache, "
                f"on `{lat['device']}`") if lat else "not measured"
    if s.get("objectives"):
        models = ("of every model of each run: SFT and, from that same SFT model, "
                  + " and ".join(STAGE_TITLES[o] for o in s["objectives"]) + " (column *stage*)")
    else:
        models = ("of each run's final model: **SFT+TPO** where the TPO stage ran, else **SFT+GRPO** where GRPO "
                  "ran, else **SFT** (column *stage*)")
    train = "the stages of the row's model: sft, plus pairs + tpo or grpo"
    return [(f"Rows: {what}; same recipe (profile `{s['profile']}`, {source}, seed {s['seed']}, stages "
            f"`{','.join(s['stages'])}`). Scores on the `{s['eval_split']}` split {models}. L2 in metres, "
            "collision rate in %, both protocols (docs/metrics.md). *scored*: samples whose answer parsed / samples "
            f"evaluated. *train (s)*: wall time of {train}. *latency (ms)*: median greedy generation "
            f"time per sample ({lat_text}). Baselines (italic) depend on the data only."), ""]


def compare_markdown(result: dict) -> str:
    rows, base = result["backbones"], result.get("baselines", {})
    head = ["Backbone", "stage", "scored", *metric_headers(), "parameters", "train (s)", "latency (ms)"]
    body = [[name, STAGE_TITLES[r["stage"]], _scored(r), *metric_cells(r), *_costs(r)] for name, r in rows.items()]
    body += [[f"*{k}* (baseline)", "—", "—", *metric_cells(b), "—", "—", "—"] for k, b in base.items()]
    lines = ["# Backbone comparison (paper Table 4)", "", *_intro(result, "backbones"), *_table(head, body), "",
             "## Paper layout (3 s averages; S = ST-P3, U = UniAD)", ""]
    compact = [[name, f"{_num(_avg(r, 'stp3', 'l2'))}/{_num(_avg(r, 'uniad', 'l2'))}",
                f"{_num(_avg(r, 'stp3', 'collision'))}/{_num(_avg(r, 'uniad', 'collision'))}"]
               for name, r in {**rows, **base}.items()]
    lines += _table(["Backbone", "L2 (S/U) (m)", "CR (S/U) (%)"], compact)
    lines += ["", *_intervals(result, "Backbone"), "![3 s averages](comparison.png)", ""]
    return "\n".join(lines)


def _intervals(result: dict, what: str) -> list[str]:
    from llavida_core.experiments_intervals import markdown

    return markdown(result["intervals"], what) if result.get("intervals") else []


def _marks(row: dict) -> list[str]:
    return ["✓" if row["components"][c] else "✗" for c in COMPONENTS]


def ablation_markdown(result: dict, notes: list[str] = ()) -> str:
    from llavida_core.experiments_labelers import labeler_markdown

    rows, base = result["ablations"], result.get("baselines", {})
    titles = [COMPONENT_TITLES[c] for c in COMPONENTS]
    head = ["Ablation", *titles, "stage", "scored", *metric_headers(), "parameters", "train (s)",
            "latency (ms)"]
    body = [[name + (f" (= {r['same_data_as']})" if r.get("same_data_as") else ""), *_marks(r),
             STAGE_TITLES[r["stage"]], _scored(r), *metric_cells(r), *_costs(r)] for name, r in rows.items()]
    body += [[f"*{k}* (baseline)", *["—"] * len(COMPONENTS), "—", "—", *metric_cells(b), "—", "—", "—"]
             for k, b in base.items()]
    lines = [f"# Dataset ablations (paper Table 2), backbone `{result['backbone']}`", "",
             *_intro(result, "NuScenes-TP components removed one at a time (✗ = removed from prompt and answer)"),
             *_table(head, body), "", "## Paper layout (3 s averages)", ""]
    compact = [[*_marks(r), _num(_avg(r, "uniad", "l2")), _num(_avg(r, "stp3", "l2")),
                _num(_avg(r, "uniad", "collision")), _num(_avg(r, "stp3", "collision"))] for r in rows.values()]
    lines += _table([*titles, "L2 UniAD (m)", "L2 ST-P3 (m)", "Col. UniAD (%)", "Col. ST-P3 (%)"],
                    compact)
    lines += labeler_markdown(result)  # the labeler axis (--labelers) only
    lines += [""] + [f"Note: {n}" for n in notes] + ([""] if notes else [])
    lines += [*_intervals(result, "Ablation"), "![3 s averages](ablation.png)", ""]
    return "\n".join(lines)


def _tick(name: str, rows: dict[str, dict]) -> str:
    if name not in rows:
        return f"{name}\n(baseline)"
    twin = rows[name].get("same_data_as")
    return f"{name}\n(= {twin})" if twin else name


def plot_averages(rows: dict[str, dict], baselines: dict[str, dict], path: Path, title: str) -> None:
    """Grouped bars: 3 s average L2 and collision per row, ST-P3 and UniAD; unscored rows say so."""
    plt = pyplot()
    names = list(rows) + list(baselines)
    data = {**rows, **baselines}
    fig, axes = plt.subplots(1, 2, figsize=(max(6.0, 1.4 * len(names) + 3), 4))
    x = np.arange(len(names))
    width = 0.38
    for ax, (metric, label) in zip(axes, (("l2", "avg L2 (m)"), ("collision", "avg collision (%)"))):
        for k, p in enumerate(PROTOCOLS):
            vals = [_avg(data[n], p, metric) for n in names]
            ax.bar(x[[v is not None for v in vals]] + (k - 0.5) * width, [v for v in vals if v is not None], width,
                   label=PROTOCOL_TITLES[p])
        for i, n in enumerate(names):
            if all(_avg(data[n], p, metric) is None for p in PROTOCOLS):
                ax.text(i, 0, "unscored", ha="center", va="bottom", rotation=90, fontsize=8, color="grey")
        ax.set_xticks(x, [_tick(n, rows) for n in names], fontsize=8, rotation=20)
        ax.set_xlim(-0.6, len(names) - 0.4)
        ax.set_ylabel(label)
        ax.set_ylim(bottom=0)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)


def write_outputs(out: Path, stem: str, result: dict, *, kind: str, notes: list[str] = ()) -> list[Path]:
    """``OUT/<stem>.json``, ``.md`` and ``.png``."""
    out = Path(out)
    write_json(out / f"{stem}.json", result)
    rows = result["backbones"] if kind == "compare" else result["ablations"]
    text = compare_markdown(result) if kind == "compare" else ablation_markdown(result, notes)
    write_text(out / f"{stem}.md", text)
    title = "Backbones: 3 s averages" if kind == "compare" else f"Ablations ({result['backbone']}): 3 s averages"
    plot_averages(rows, result.get("baselines", {}), out / f"{stem}.png", title)
    return [out / f"{stem}.{ext}" for ext in ("json", "md", "png")]
