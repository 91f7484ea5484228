"""``llavida bench evaluator``: random samples, the vectorised evaluator timed, checked against the loop."""

from __future__ import annotations

import resource
import sys
import time

import numpy as np

from llavida_core.evaluation.metrics import GRID, N_STEPS, PACKED_WIDTH, PROTOCOLS, evaluate_arrays
from llavida_core.evaluation.reference import evaluate_reference

# Random samples `bench evaluator` may generate: each holds 60 kB of packed maps (both protocols), so 50 000
# are 3 GB and about 4 minutes of the per-sample loop (10**9 used to allocate until the process was killed).
MAX_BENCH_SAMPLES = 50_000


def random_samples(n: int, seed: int = 0, chunk: int = 512) -> dict[str, np.ndarray]:
    """Random but plausible samples: forward-driving trajectories, some masked steps, some waypoints
    placed within 1e-9 m of a cell boundary (where truncation decides), some far off the grid, and
    sparse packed maps with a few dense blocks so that both GT and predicted boxes collide sometimes.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(1, N_STEPS + 1) * 0.5
    speed = rng.uniform(0.0, 15.0, size=(n, 1))
    lateral = rng.normal(0.0, 0.3, size=(n, 1)) * t**2
    gt = np.stack([lateral, speed * t], axis=-1).astype(np.float32)
    pred = gt.astype(np.float64) + rng.normal(0.0, 0.6, size=gt.shape)
    edge = rng.random(pred.shape) < 0.15  # on a 0.25 m lattice: box edges and cell edges both lie there
    pred[edge] = np.round(pred[edge] * 4.0) / 4.0 + rng.choice([-1e-9, 0.0, 1e-9], size=int(edge.sum()))
    far = rng.random(n) < 0.01
    pred[far] *= 8.0
    mask = np.ones_like(gt)
    ends = rng.integers(3, N_STEPS, size=n)
    short = rng.random(n) < 0.05
    for i in np.flatnonzero(short):
        mask[i, ends[i]:] = 0.0
        gt[i, ends[i]:] = 0.0
    occ = {}
    for protocol in PROTOCOLS:
        packed = np.empty((n, N_STEPS, GRID, PACKED_WIDTH), dtype=np.uint8)
        for lo in range(0, n, chunk):
            hi = min(n, lo + chunk)
            bits = rng.integers(0, 256, size=(hi - lo, N_STEPS, GRID, PACKED_WIDTH), dtype=np.uint8)
            for _ in range(9):  # AND of 10 random bytes: about one cell in 1024 occupied
                bits &= rng.integers(0, 256, size=bits.shape, dtype=np.uint8)
            rows = rng.integers(60, 190, size=hi - lo)
            cols = rng.integers(10, 15, size=hi - lo)
            for k in np.flatnonzero(rng.random(hi - lo) < 0.5):  # a 4 m x 4 m object near the ego's path
                bits[k, :, rows[k]:rows[k] + 8, cols[k]] = 0xFF
            packed[lo:hi] = bits
        occ[protocol] = packed
    return {"pred": pred, "gt_traj": gt, "gt_mask": mask, "occ_stp3": occ["stp3"], "occ_uniad": occ["uniad"]}


def _peak_rss_mb() -> float:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024.0 * 1024.0) if sys.platform == "darwin" else peak / 1024.0


def bench_evaluator(samples: int, seed: int = 0, repeats: int = 3, loop: bool = True) -> dict:
    """Time :func:`evaluate_arrays` (both protocols, best of ``repeats``) and the per-sample reference."""
    data = random_samples(samples, seed)
    args = (data["pred"], data["gt_traj"], data["gt_mask"], data["occ_stp3"], data["occ_uniad"], PROTOCOLS)
    best = float("inf")
    for _ in range(max(1, repeats)):
        start = time.perf_counter()
        fast = evaluate_arrays(*args)
        best = min(best, time.perf_counter() - start)
    result = {"samples": samples, "vectorised_s": round(best, 4)}
    if loop:
        start = time.perf_counter()
        slow = evaluate_reference(data["pred"], data["gt_traj"], data["gt_mask"],
                                  {"stp3": data["occ_stp3"], "uniad": data["occ_uniad"]}, PROTOCOLS)
        result["per_sample_loop_s"] = round(time.perf_counter() - start, 4)
        result["identical"] = fast == slow
    else:
        result["per_sample_loop_s"] = None
        result["identical"] = None
    result["peak_rss_mb"] = round(_peak_rss_mb(), 1)
    return result
