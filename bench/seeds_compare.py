"""Seed-aware comparisons across two multi-seed experiments that share their SFT models and val set.

    python bench/seeds_compare.py --runs tpo=RUNS_A --runs grpo=RUNS_B [--json OUT.json]

Each ``NAME=DIR`` is an output of ``llavida train --seeds ...`` (``DIR/seed-<k>/eval/*_per_sample.npz``). The
system ``sft`` and the baselines are read from the first; each further directory adds its own objective's
stage. Prints, for UniAD avg L2 and CCR, every objective against SFT and against each other with the
hierarchical bootstrap over seeds (docs/metrics.md "Comparisons"), and each system's map metrics.
Results go to docs/benchmarks.md ("Map-aware RL over three seeds").
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def _seed_dirs(root: Path) -> list[Path]:
    dirs = sorted(root.glob("seed-*"), key=lambda p: int(p.name.split("-")[1]))
    if not dirs:
        raise SystemExit(f"{root}: no seed-<k> run directories")
    return dirs


def _load(dirs: list[Path], rel: str) -> list[dict]:
    from llavida_core.evaluation import per_sample

    return [per_sample.read(d / "eval" / rel) for d in dirs]


def _metric(runs: list[dict], key: str) -> np.ndarray:
    from llavida_core.evaluation import per_sample
    from llavida_core.evaluation.comparisons import sample_ccr

    if key == "ccr":  # over the samples with a map and a complete future (the same for every system: data only)
        scored = runs[0]["map_scored"]
        return np.stack([sample_ccr(r)[scored] for r in runs])
    if key in ("dac", "pdms"):  # percent of the scored samples (higher is better)
        scored = runs[0]["map_scored"]
        return np.stack([100.0 * r[key][scored].astype(np.float64) for r in runs])
    return np.stack([per_sample.sample_avg_l2(r, key) for r in runs])


def main() -> None:
    from llavida_core.evaluation import stats

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", action="append", required=True, help="NAME=DIR (NAME: the objective stage)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    named = [item.partition("=") for item in args.runs]
    first = _seed_dirs(Path(named[0][2]))
    systems = {"sft": _load(first, "sft_per_sample.npz"),
               "constant-velocity": _load(first, "baselines/constant-velocity_per_sample.npz"),
               "ego-mlp": _load(first, "baselines/ego-mlp_per_sample.npz")}
    for name, _, root in named:
        systems[name] = _load(_seed_dirs(Path(root)), f"{name}_per_sample.npz")
    objectives = [name for name, _, _ in named]
    pairs = [(o, "sft") for o in objectives] + [(b, a) for i, a in enumerate(objectives) for b in objectives[i + 1:]]
    pairs += [(o, base) for o in ["sft", *objectives] for base in ("constant-velocity", "ego-mlp")]
    result = {"seeds": len(first), "comparisons": {}, "means": {}}
    for name, runs in systems.items():
        result["means"][name] = {k: float(_metric(runs, k).mean()) for k in ("uniad", "stp3", "ccr", "dac", "pdms")}
    for b, a in pairs:
        for key, label in (("uniad", "UniAD avg L2"), ("ccr", "CCR")):
            c = stats.hierarchical(_metric(systems[a], key), _metric(systems[b], key))
            result["comparisons"][f"{b}_vs_{a}_{key}"] = {**c.as_dict(), "sentence": stats.sentence(b, a, label, c)}
    for name, m in result["means"].items():
        print(f"{name}: UniAD {m['uniad']:.3f} m, ST-P3 {m['stp3']:.3f} m, CCR {m['ccr']:.2f} %, "
              f"DAC {m['dac']:.1f} %, PDMS {m['pdms']:.1f}")
    for entry in result["comparisons"].values():
        print(entry["sentence"])
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
