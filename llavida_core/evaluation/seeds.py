"""Several seeds of one recipe: each row's mean with its hierarchical interval, and each comparison's
verdict with seed noise counted (docs/metrics.md "Comparisons", :func:`llavida_core.evaluation.stats.hierarchical`).

Reads ``RUN/eval/<stage>_per_sample.npz`` and ``RUN/eval/baselines/<kind>_per_sample.npz`` of each seed's run
directory; the seeds must have scored the same samples (the same val tokens), or the summary refuses.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from llavida_core.errors import UserError
from llavida_core.evaluation import per_sample, stats

SYSTEM_FILES = {"sft": "sft_per_sample.npz", "tpo": "tpo_per_sample.npz", "grpo": "grpo_per_sample.npz",
                "constant-velocity": "baselines/constant-velocity_per_sample.npz",
                "ego-mlp": "baselines/ego-mlp_per_sample.npz"}


def load_systems(run_dirs: list[Path]) -> dict[str, list[dict]]:
    """system -> its per-sample arrays in each seed's run, for the systems every seed has."""
    found: dict[str, list[dict]] = {}
    for name, rel in SYSTEM_FILES.items():
        paths = [Path(d) / "eval" / rel for d in run_dirs]
        if all(p.is_file() for p in paths):
            found[name] = [per_sample.read(p) for p in paths]
    if not found:
        raise UserError(f"{run_dirs[0]}: no per-sample scores under eval/ (run the eval stage first)")
    first = next(iter(found.values()))[0]["tokens"]
    for name, runs in found.items():
        for d, arrays in zip(run_dirs, runs):
            if arrays["tokens"].tolist() != first.tolist():
                raise UserError(f"{d}/eval: {name} scored other samples than {run_dirs[0]}/eval "
                                "(the seeds must share the val set)")
    return found


def _stack(runs: list[dict], protocol: str) -> np.ndarray:
    return np.stack([per_sample.sample_avg_l2(r, protocol) for r in runs])


def summary(run_dirs: list[Path], pairs: list[tuple[str, str]], titles: dict[str, str]) -> dict:
    """``{"seeds", "samples", "rows": {system: {protocol: {mean, low, high}}}, "comparisons": {...}}``."""
    systems = load_systems(run_dirs)
    rows = {}
    for name, runs in systems.items():
        rows[name] = {}
        for protocol in ("uniad", "stp3"):
            s = _stack(runs, protocol)
            c = stats.hierarchical(np.zeros_like(s), s)  # the interval of the mean itself (b - 0)
            rows[name][protocol] = {"mean": c.mean_b, "low": c.diff_low, "high": c.diff_high}
    comparisons = {}
    for b, a in pairs:
        if a in systems and b in systems:
            c = stats.hierarchical(_stack(systems[a], "uniad"), _stack(systems[b], "uniad"))
            comparisons[f"{b}_vs_{a}"] = {**c.as_dict(), "a": titles.get(a, a), "b": titles.get(b, b),
                                          "sentence": stats.sentence(titles.get(b, b), titles.get(a, a),
                                                                     "UniAD avg L2", c)}
    n = len(next(iter(systems.values()))[0]["tokens"])
    return {"seeds": len(run_dirs), "samples": n, "rows": rows, "comparisons": comparisons}


def markdown(result: dict, titles: dict[str, str]) -> str:
    """The table (mean [95 % interval]) and the verdict lines."""
    k = result["seeds"]
    note = ("hierarchical bootstrap: seeds, then samples" if k > 1
            else "one seed: seed noise is not counted")
    lines = [f"# Recipe over {k} seed{'s' if k > 1 else ''} ({result['samples']} val samples each)", "",
             f"Mean avg L2 with its 95 % interval ({note}); unparsed answers scored as standing still.", "",
             "| system | UniAD avg L2 (m) | ST-P3 avg L2 (m) |", "|---|---|---|"]
    for name, row in result["rows"].items():
        cells = [f"{row[p]['mean']:.3f} [{row[p]['low']:.3f}, {row[p]['high']:.3f}]" for p in ("uniad", "stp3")]
        lines.append(f"| {titles.get(name, name)} | {cells[0]} | {cells[1]} |")
    lines += ["", *[f"- {c['sentence']}" for c in result["comparisons"].values()]]
    return "\n".join(lines) + "\n"
