"""Paired intervals on known cases, their coverage on simulated data, and the hierarchical bootstrap."""

from __future__ import annotations

import numpy as np
import pytest

from llavida_core.evaluation import stats


def test_constant_shift_gives_a_zero_width_interval_at_the_shift():
    rng = np.random.default_rng(1)
    a = rng.uniform(0.5, 2.0, 200)
    c = stats.paired(a, a - 0.1)
    assert c.diff == pytest.approx(-0.1)
    assert c.diff_low == pytest.approx(-0.1) and c.diff_high == pytest.approx(-0.1)
    assert c.verdict == "better"
    assert c.rel == pytest.approx(100 * (-0.1 / a.mean()))


def test_identical_systems_include_zero_and_say_so():
    rng = np.random.default_rng(2)
    a = rng.uniform(0.5, 2.0, 150)
    b = a + rng.normal(0, 0.2, 150)
    b = b - (b.mean() - a.mean())  # the same mean, paired noise
    c = stats.paired(a, b)
    assert c.diff_low < 0 < c.diff_high and c.rel_low < 0 < c.rel_high
    assert c.verdict == "not distinguishable"
    assert "not distinguishable" in stats.sentence("B", "A", "UniAD avg L2", c)


def test_same_inputs_same_bounds_and_worse_is_named():
    rng = np.random.default_rng(3)
    a = rng.uniform(0.5, 2.0, 120)
    b = a * 1.2 + rng.normal(0, 0.05, 120)
    c1, c2 = stats.paired(a, b), stats.paired(a, b)
    assert c1 == c2
    assert c1.verdict == "worse" and c1.rel_low > 0
    assert c1.p_value is not None and c1.p_value < 1e-6


def test_paired_interval_covers_the_true_mean_about_95_percent():
    rng = np.random.default_rng(4)
    hits, trials = 0, 200
    for k in range(trials):
        a = rng.exponential(1.0, 60)
        b = a + 0.3 + rng.normal(0, 1.0, 60)  # the true mean difference is 0.3
        c = stats.paired(a, b, n_resamples=1000, seed=k)
        hits += c.diff_low <= 0.3 <= c.diff_high
    assert 0.90 <= hits / trials <= 0.99


def test_hierarchical_counts_seed_noise():
    rng = np.random.default_rng(5)
    base = rng.uniform(0.5, 2.0, 300)
    a = np.stack([base] * 3)
    # each seed's b is a's shifted by a seed-level offset: -0.2, 0.0, +0.2 (mean 0)
    b = np.stack([base + off for off in (-0.2, 0.0, 0.2)])
    c = stats.hierarchical(a, b, n_resamples=2000)
    assert c.seeds == 3 and c.diff == pytest.approx(0.0, abs=1e-12)
    assert c.diff_low < -0.05 and c.diff_high > 0.05  # wide: the seeds disagree
    # one seed alone with its offset is a zero-width shift: the sample bootstrap cannot see seed noise
    one = stats.hierarchical(a[:1], b[2:], n_resamples=500)
    assert one.diff_low == pytest.approx(0.2) and one.diff_high == pytest.approx(0.2)


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError):
        stats.paired(np.ones(3), np.ones(4))
    with pytest.raises(ValueError):
        stats.hierarchical(np.ones((2, 3)), np.ones((3, 3)))


def test_a_zero_mean_gives_no_relative_change_and_json_ready_output():
    import json

    a = np.zeros(50)
    b = np.r_[np.zeros(45), np.full(5, 100.0)]
    c = stats.paired(a, b)
    d = c.as_dict()
    assert d["rel"] is None and d["diff"] == pytest.approx(10.0)
    json.dumps(d, allow_nan=False)
    assert "(difference)" in stats.sentence("B", "A", "collision", c)


def test_our_paired_percentile_interval_is_scipys():
    from scipy.stats import bootstrap

    rng = np.random.default_rng(6)
    a = rng.gamma(2.0, 0.5, 400)
    b = a * 0.95 + rng.normal(0, 0.3, 400)
    ours = stats.paired(a, b, n_resamples=20000)
    ref = bootstrap((a, b), lambda x, y, axis=-1: np.mean(y, axis=axis) - np.mean(x, axis=axis), paired=True,
                    vectorized=True, n_resamples=20000, method="percentile", random_state=np.random.default_rng(7))
    width = ref.confidence_interval.high - ref.confidence_interval.low
    assert abs(ours.diff_low - ref.confidence_interval.low) < 0.05 * width  # Monte-Carlo error only
    assert abs(ours.diff_high - ref.confidence_interval.high) < 0.05 * width
