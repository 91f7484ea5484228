"""Is a difference real? Paired bootstrap intervals, a paired test, and a seed-aware (hierarchical)
bootstrap for per-sample scores (docs/metrics.md "Comparisons").

Everything is seeded: the same inputs give the same bounds. Lower is better for every score compared here
(L2, collision and curb rates); the relative change is ``mean(b) / mean(a) - 1`` of system b against a.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

N_RESAMPLES = 2000  # the minimum: 6019 samples x 3 seeds within 5 s
CONFIDENCE = 0.95
SEED = 0
METHOD = "paired percentile"
WORDS = {"better": "better", "worse": "worse", "tie": "not distinguishable"}


@dataclass(frozen=True)
class Comparison:
    """b against a on the same samples."""

    samples: int
    mean_a: float
    mean_b: float
    diff: float  # mean(b) - mean(a)
    diff_low: float
    diff_high: float
    rel: float  # mean(b) / mean(a) - 1, in %
    rel_low: float
    rel_high: float
    p_value: float | None  # Wilcoxon signed-rank, two-sided
    verdict: str  # better / worse / not distinguishable (b against a)
    method: str
    resamples: int
    confidence: float
    seeds: int = 1

    def as_dict(self) -> dict:
        """JSON-ready: an undefined number (a relative change against a zero mean) is None."""
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(self).items()}


def _verdict(low: float, high: float) -> str:
    if high < 0:
        return WORDS["better"]
    if low > 0:
        return WORDS["worse"]
    return WORDS["tie"]


def _decide(d_low: float, d_high: float, r_low: float, r_high: float) -> str:
    """The verdict read off the interval the report prints (the relative one; the difference's if undefined)."""
    if math.isfinite(r_low) and math.isfinite(r_high):
        return _verdict(r_low, r_high)
    return _verdict(d_low, d_high)


def _resampled_means(a: np.ndarray, b: np.ndarray, n_resamples: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Means of a and b over ``n_resamples`` paired resamples (the same sample indices for both), in chunks."""
    rng = np.random.default_rng(seed)
    n = len(a)
    ma, mb = np.empty(n_resamples), np.empty(n_resamples)
    chunk = max(1, 2_000_000 // n)  # bounds the index array to ~16 MB
    for start in range(0, n_resamples, chunk):
        k = min(chunk, n_resamples - start)
        idx = rng.integers(0, n, size=(k, n), dtype=np.int32)
        ma[start:start + k] = np.take(a, idx).sum(axis=1) / n
        mb[start:start + k] = np.take(b, idx).sum(axis=1) / n
    return ma, mb


def _percentiles(values: np.ndarray) -> tuple[float, float]:
    q = [(1 - CONFIDENCE) / 2 * 100, (1 + CONFIDENCE) / 2 * 100]
    low, high = np.percentile(values, q)
    return float(low), float(high)


def wilcoxon_p(a, b) -> float | None:
    """Two-sided Wilcoxon signed-rank p-value of b - a; None when every pair is equal."""
    from scipy.stats import wilcoxon

    d = np.asarray(b, dtype=np.float64) - np.asarray(a, dtype=np.float64)
    if not np.any(d != 0):
        return None
    return float(wilcoxon(d, zero_method="wilcox").pvalue)


def paired(a, b, n_resamples: int = N_RESAMPLES, seed: int = SEED) -> Comparison:
    """b against a, paired sample for sample: mean difference and relative change with their 95 % percentile
    intervals over the same resamples (scipy's ``bootstrap(paired=True, method="percentile")`` computes the
    same interval; ours draws the indices once for both statistics, which keeps 6019 samples x 3 seeds within
    the statistics budget; tests/test_stats.py checks the two agree)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1 or len(a) == 0:
        raise ValueError(f"paired scores need two equal 1-D arrays, got {a.shape} and {b.shape}")
    ma, mb = float(a.mean()), float(b.mean())
    if np.all(b - a == (b - a)[0]):  # a constant shift (or equal systems): the interval is the point
        d_low = d_high = mb - ma
        rel = r_low = r_high = 100.0 * (mb / ma - 1.0) if ma else math.nan
    else:
        ra, rb = _resampled_means(a, b, n_resamples, seed)
        d_low, d_high = _percentiles(rb - ra)
        rel = 100.0 * (mb / ma - 1.0) if ma else math.nan
        with np.errstate(divide="ignore", invalid="ignore"):
            r_low, r_high = _percentiles(100.0 * (rb / ra - 1.0)) if ma else (math.nan, math.nan)
        if not (math.isfinite(r_low) and math.isfinite(r_high)):
            r_low = r_high = math.nan
    return Comparison(len(a), ma, mb, mb - ma, d_low, d_high, rel, r_low, r_high, wilcoxon_p(a, b),
                      _decide(d_low, d_high, r_low, r_high), METHOD, n_resamples, CONFIDENCE)


def hierarchical(a, b, n_resamples: int = N_RESAMPLES, seed: int = SEED) -> Comparison:
    """b against a over seeds: ``a``, ``b`` are (S, N) per-seed per-sample scores on the same N samples.

    Each resample draws S seeds with replacement, then N samples with replacement (the same samples for a and
    b and for every drawn seed, so the pairing holds), and takes the mean over both; percentile interval.
    With one seed this is the paired percentile bootstrap, and seed noise is not counted.
    """
    a = np.atleast_2d(np.asarray(a, dtype=np.float64))
    b = np.atleast_2d(np.asarray(b, dtype=np.float64))
    if a.shape != b.shape or a.size == 0:
        raise ValueError(f"hierarchical scores need two equal (seeds, samples) arrays, got {a.shape}, {b.shape}")
    s, n = a.shape
    rng = np.random.default_rng(seed)
    diffs = np.empty(n_resamples)
    rels = np.empty(n_resamples)
    for start in range(0, n_resamples, 500):  # chunks bound the memory to 500 x N
        k = min(500, n_resamples - start)
        seeds = rng.integers(0, s, size=(k, s))
        picks = rng.integers(0, n, size=(k, n))
        ma = a[seeds[:, :, None], picks[:, None, :]].mean(axis=(1, 2))
        mb = b[seeds[:, :, None], picks[:, None, :]].mean(axis=(1, 2))
        diffs[start:start + k] = mb - ma
        with np.errstate(divide="ignore", invalid="ignore"):
            rels[start:start + k] = 100.0 * (mb / ma - 1.0)
    d_low, d_high = _percentiles(diffs)
    r_low, r_high = _percentiles(rels) if np.isfinite(rels).all() else (math.nan, math.nan)  # a zero mean
    ma, mb = float(a.mean()), float(b.mean())
    rel = 100.0 * (mb / ma - 1.0) if ma else math.nan
    return Comparison(n, ma, mb, mb - ma, d_low, d_high, rel, r_low, r_high, wilcoxon_p(a.mean(0), b.mean(0)),
                      _decide(d_low, d_high, r_low, r_high), "hierarchical percentile", n_resamples, CONFIDENCE,
                      seeds=s)


def sentence(name_b: str, name_a: str, metric: str, c: Comparison) -> str:
    """'SFT+TPO vs SFT: UniAD avg L2 -3.7 % [-6.1 %, -1.2 %] (95 % paired bootstrap, 102 samples): better'.
    Against a zero mean (no collision at all) the difference is given instead of the relative change."""
    kind = "hierarchical bootstrap over seeds" if c.seeds > 1 else "paired bootstrap"
    seeds = f", {c.seeds} seeds" if c.seeds > 1 else ""
    if all(math.isfinite(v) for v in (c.rel, c.rel_low, c.rel_high)):
        change = f"{c.rel:+.1f} % [{c.rel_low:+.1f} %, {c.rel_high:+.1f} %]"
    else:
        change = f"{c.diff:+.3g} [{c.diff_low:+.3g}, {c.diff_high:+.3g}] (difference)"
    return (f"{name_b} vs {name_a}: {metric} {change} ({round(100 * c.confidence)} % {kind}, "
            f"{c.samples} samples{seeds}): {c.verdict}")
