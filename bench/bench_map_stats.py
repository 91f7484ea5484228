"""Benchmark of the map metrics and the comparison statistics at nuScenes val size.

    python bench/bench_map_stats.py [--samples 6019] [--seeds 3] [--json OUT.json]

Map metrics: CCR, DAC and PDMS-nuScenes (``llavida_core.evaluation.map_metrics.map_values``) of one system on
``--samples`` samples whose map GT looks like a nuScenes patch (a road with both edges, a curve and a side
street: ~10 boundary lines of 20 points, a drivable polygon of ~200 vertices with a hole), occupancy with a
few objects. Statistics: the paired bootstrap of two systems (three metrics) and the hierarchical bootstrap
over ``--seeds`` seeds. Targets (issues): map metrics <= 10 s, statistics <= 5 s, on 2 cores.
Results go to docs/benchmarks.md ("Map metrics and statistics").
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np


def _map_gt(n: int):
    from llavida_core.evaluation.map_gt import resampled_boundary
    from llavida_core.evaluation.map_metrics import MapGT

    ys = np.linspace(-51.0, 51.0, 400)
    curve = np.stack([12.0 + 0.004 * ys * ys, ys], -1)
    lines = [np.stack([np.full_like(ys, -8.25), ys], -1), np.stack([np.full_like(ys, 12.25), ys], -1), curve]
    xs = np.linspace(-25.0, -8.25, 60)
    lines += [np.stack([xs, np.full_like(xs, y0)], -1) for y0 in (20.0, 28.0, -15.0, -7.0, 35.0, 43.0, -30.0)]
    boundary = resampled_boundary(lines)
    t = np.linspace(0, 2 * np.pi, 200)
    exterior = np.stack([2.0 + 14.0 * np.cos(t), 60.0 * np.sin(t)], -1)
    hole = np.stack([20.0 + np.cos(t[:20]), 5.0 + np.sin(t[:20])], -1)
    return MapGT(has_map=np.ones(n, bool), boundary=[boundary] * n, drivable=[[(exterior, [hole])]] * n)


def bench_map(n: int) -> dict:
    from llavida_core.evaluation.map_metrics import map_block, map_values

    rng = np.random.default_rng(0)
    t = np.arange(1, 7) * 0.5
    speed = rng.uniform(0, 14, (n, 1))
    gt = np.stack([rng.normal(0, 0.3, (n, 6)) * t, speed * t], -1)
    pred = gt + rng.normal(0, 0.6, gt.shape) * t[:, None]
    occ = np.zeros((n, 6, 200, 25), np.uint8)
    occ[:, :, 120:130, 10:14] = 0xFF  # an object ahead and to the right
    map_gt = _map_gt(n)
    start = time.perf_counter()
    values = map_values(pred, gt, np.ones((n, 6, 2)), occ, map_gt, np.arange(n))
    seconds = time.perf_counter() - start
    return {"samples": n, "seconds": round(seconds, 2), "block": map_block(values)}


def bench_stats(n: int, seeds: int) -> dict:
    from llavida_core.evaluation import stats

    rng = np.random.default_rng(1)
    a = rng.gamma(2.0, 0.5, (seeds, n))
    b = a * 0.97 + rng.normal(0, 0.2, (seeds, n)).clip(-0.5, 0.5)
    start = time.perf_counter()
    for _ in range(3):  # three metrics, as the comparisons block
        stats.paired(a[0], b[0])
    paired_s = time.perf_counter() - start
    start = time.perf_counter()
    c = stats.hierarchical(a, b)
    hier_s = time.perf_counter() - start
    return {"samples": n, "seeds": seeds, "paired_3_metrics_s": round(paired_s, 2), "hierarchical_s": round(hier_s, 2),
            "total_s": round(paired_s + hier_s, 2), "example": stats.sentence("b", "a", "L2", c)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=6019)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    result = {"machine": platform.processor() or platform.machine(), "map": bench_map(args.samples),
              "stats": bench_stats(args.samples, args.seeds)}
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
