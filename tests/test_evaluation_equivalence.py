"""The vectorised evaluator against the per-sample reference loop: identical numbers, always."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from llavida_core.evaluation.bench import bench_evaluator, random_samples
from llavida_core.evaluation.metrics import PROTOCOLS, evaluate_arrays
from llavida_core.evaluation.reference import box_cells, evaluate_reference


def both(pred, gt, mask, occ_stp3, occ_uniad):
    fast = evaluate_arrays(pred, gt, mask, occ_stp3, occ_uniad, PROTOCOLS)
    slow = evaluate_reference(pred, gt, mask, {"stp3": occ_stp3, "uniad": occ_uniad}, PROTOCOLS)
    return fast, slow


def test_reference_box_is_the_polygon_fill_of_the_spec():
    cells = set(box_cells())
    assert cells == {(r, c) for r in range(97, 105) for c in range(98, 102)}


def test_identical_on_seeded_random_samples():
    d = random_samples(400, seed=3)
    fast, slow = both(d["pred"], d["gt_traj"], d["gt_mask"], d["occ_stp3"], d["occ_uniad"])
    assert fast == slow
    # the data exercise what they should: collisions of both kinds and excluded GT steps
    for p in PROTOCOLS:
        assert fast[p]["gt_collision_samples"] > 0
        assert sum(fast[p]["per_step"]["box_collision"]) > 0


# Coordinates on and within a hair of the 0.25 m lattice, where box edges and cell edges lie.
near_edge = st.builds(lambda k, eps: k * 0.25 + eps, st.integers(-220, 220),
                      st.sampled_from([0.0, 1e-12, -1e-12, 1e-9, -1e-9, 1e-3, -1e-3, 0.124999, 0.125]))
border = st.one_of(st.floats(-50.4, -49.6), st.floats(49.6, 50.4))  # where truncation toward zero matters
coord = st.one_of(near_edge, border, st.floats(-60, 60), st.floats(-1e7, 1e7))


@st.composite
def samples(draw):
    n = draw(st.integers(1, 4))
    pred = np.array(draw(st.lists(coord, min_size=n * 12, max_size=n * 12)), dtype=np.float64).reshape(n, 6, 2)
    gt = np.array(draw(st.lists(near_edge, min_size=n * 12, max_size=n * 12)), np.float32).reshape(n, 6, 2)
    mask = np.array(draw(st.lists(st.sampled_from([0.0, 1.0]), min_size=n * 12, max_size=n * 12)),
                    np.float32).reshape(n, 6, 2)
    seed = draw(st.integers(0, 2**31))
    rng = np.random.default_rng(seed)
    occ = {}
    for p in PROTOCOLS:
        dense = np.zeros((n, 6, 200, 200), dtype=bool)
        # blocks around the ego and the border, so near-edge boxes sit half on, half off them
        for _ in range(draw(st.integers(0, 6))):
            u = rng.random()
            if u < 0.5:
                r, c = rng.integers(85, 115), rng.integers(90, 110)
            elif u < 0.8:  # on the border rows / columns
                r, c = rng.choice([0, 196]), rng.integers(0, 200)
                if rng.random() < 0.5:
                    r, c = c, r
            else:
                r, c = rng.integers(0, 200, size=2)
            dense[rng.integers(0, n), rng.integers(0, 6), r:r + rng.integers(1, 6), c:c + rng.integers(1, 4)] = True
        for _ in range(draw(st.integers(0, 3))):  # around a predicted waypoint's own cell
            i, t = rng.integers(0, n), rng.integers(0, 6)
            x = -pred[i, t, 0] if p == "stp3" else pred[i, t, 0]
            r = int(np.clip((pred[i, t, 1] + 49.75) / 0.5, 0, 199))
            c = int(np.clip((x + 49.75) / 0.5, 0, 199))
            if p == "stp3":  # stored image-like: both axes reversed relative to the metric's cells
                r, c = 199 - r, 199 - c
            dense[i, t, max(r - 1, 0):r + 2, max(c - 1, 0):c + 2] = True
        occ[p] = np.packbits(dense, axis=-1)
    return pred, gt, mask, occ["stp3"], occ["uniad"]


@settings(max_examples=80, deadline=None)
@given(samples())
def test_identical_on_adversarial_samples(data):
    fast, slow = both(*data)
    assert fast == slow


def test_bench_reports_identical_and_the_contract_keys():
    result = bench_evaluator(300, seed=1, repeats=1)
    assert set(result) == {"samples", "vectorised_s", "per_sample_loop_s", "identical", "peak_rss_mb"}
    assert result["samples"] == 300
    assert result["identical"] is True
    assert result["vectorised_s"] < result["per_sample_loop_s"]
