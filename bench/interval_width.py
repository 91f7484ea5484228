"""How wide is the 95 % paired interval of "B vs A" for a given number of val samples?

    python bench/interval_width.py --run RUN [--a sft] [--b tpo] [--sizes 60,120,240,480,880] [--draws 20]
                                   [--png docs/interval_width.png] [--json OUT.json]

``RUN`` is a ``llavida train`` run whose eval stage scored many val samples (``--set eval.max_samples=880``):
``RUN/eval/<a>_per_sample.npz`` and ``<b>_per_sample.npz``. For each size n it draws ``--draws`` seeded subsets
of n samples (without replacement) and takes the paired bootstrap interval of the relative change in UniAD avg
L2 on each (llavida_core/evaluation/stats.py, 2000 resamples); it prints the median width and the share of
subsets whose verdict is not "not distinguishable", and extrapolates width ~ c / sqrt(n) from the largest size
to say how many samples an effect of a given size needs. Results: docs/benchmarks.md ("How many val samples resolve TPO vs SFT").
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np


def widths(a: np.ndarray, b: np.ndarray, sizes: list[int], draws: int) -> list[dict]:
    from llavida_core.evaluation import stats

    rng = np.random.default_rng(0)
    rows = []
    for n in sizes:
        if n > len(a):
            continue
        got, decided = [], 0
        for _ in range(draws if n < len(a) else 1):
            pick = rng.choice(len(a), size=n, replace=False)
            c = stats.paired(a[pick], b[pick])
            got.append(c.rel_high - c.rel_low)
            decided += c.verdict != stats.WORDS["tie"]
        rows.append({"samples": n, "median_width_pct": float(np.median(got)), "draws": len(got),
                     "decided_share": decided / len(got)})
    return rows


def fit(rows: list[dict]) -> float:
    """c in width = c / sqrt(n), from the largest size: the per-sample differences are heavy-tailed, so small
    subsets often miss the few samples that dominate the variance and come out too narrow (and too often
    "decided"); the largest set estimates the spread best."""
    last = max(rows, key=lambda r: r["samples"])
    return float(last["median_width_pct"] * math.sqrt(last["samples"]))


def plot(rows: list[dict], c: float, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = np.array([r["samples"] for r in rows])
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    ax.plot(n, [r["median_width_pct"] for r in rows], "o-", label="measured (median over subsets)")
    grid = np.linspace(n.min(), max(n.max(), 3000), 200)
    ax.plot(grid, c / np.sqrt(grid), "--", label=f"{c:.0f} / sqrt(n)")
    ax.set_xlabel("val samples")
    ax.set_ylabel("95 % interval width (points of %)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    from llavida_core.evaluation import per_sample

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--a", default="sft")
    ap.add_argument("--b", default="tpo")
    ap.add_argument("--sizes", default="60,120,240,480,880")
    ap.add_argument("--draws", type=int, default=20)
    ap.add_argument("--png", default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    ev = Path(args.run) / "eval"
    a, b = per_sample.read(ev / f"{args.a}_per_sample.npz"), per_sample.read(ev / f"{args.b}_per_sample.npz")
    ia, ib = per_sample.shared(a, b, args.a, args.b)
    sa, sb = per_sample.sample_avg_l2(a, "uniad")[ia], per_sample.sample_avg_l2(b, "uniad")[ib]
    rows = widths(sa, sb, [int(s) for s in args.sizes.split(",")], args.draws)
    c = fit(rows)
    rel = 100 * (sb.mean() / sa.mean() - 1)
    print(f"{args.b} vs {args.a} on all {len(sa)} samples: {rel:+.1f} % UniAD avg L2")
    print("| val samples | median 95 % width (points) | subsets with a verdict | draws |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| {r['samples']} | {r['median_width_pct']:.1f} | {100 * r['decided_share']:.0f} % | {r['draws']} |")
    # an effect e is resolved (the interval excludes 0) about when the half-width c / (2 sqrt n) < |e|
    need = {e: math.ceil((c / (2 * e)) ** 2) for e in (2, 3.7, 5, 10)}
    print(f"width ~ {c:.0f} / sqrt(n); samples needed to resolve an effect of "
          + ", ".join(f"{e} %: {k}" for e, k in need.items()))
    if args.png:
        plot(rows, c, Path(args.png), f"{args.b} vs {args.a}: UniAD avg L2 interval width")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "c": c, "rel_all": rel, "need": need}, indent=1))


if __name__ == "__main__":
    main()
