"""Golden cases built by hand from docs/metrics.md (both stored layouts, the quirks that decide numbers)."""

import numpy as np
import pytest

from llavida_core.evaluation import GroundTruth, evaluate, evaluate_arrays
from llavida_core.evaluation.metrics import BOX_CELLS

FAR_GT = np.tile([0.0, 40.0], (6, 1))  # a GT whose box sits at rows ~177-184, away from the test cells


def maps(n=1):
    return np.zeros((n, 6, 200, 200), dtype=bool)


def packed(dense):
    return np.packbits(dense, axis=-1)


def run(pred, dense, protocol, gt=None, mask=None):
    pred = np.asarray(pred, dtype=np.float64).reshape(-1, 6, 2)
    n = len(pred)
    gt = np.broadcast_to(FAR_GT if gt is None else gt, (n, 6, 2)).astype(np.float32)
    mask = np.ones((n, 6, 2), np.float32) if mask is None else mask
    occ = packed(dense)
    return evaluate_arrays(pred, gt, mask, occ, occ, protocols=(protocol,))[protocol]


def hit_cells(protocol, pred_xy=(0.0, 0.0), rows=range(88, 112), cols=range(90, 110)):
    """The stored cells whose occupancy makes a box at ``pred_xy`` collide (one sample per cell)."""
    cells = [(r, c) for r in rows for c in cols]
    dense = maps(len(cells))
    for k, (r, c) in enumerate(cells):
        dense[k, :, r, c] = True
    pred = np.tile(pred_xy, (len(cells), 6, 1))
    occ = packed(dense)
    gt = np.broadcast_to(FAR_GT, pred.shape).astype(np.float32)
    from llavida_core.evaluation.metrics import per_sample

    box = per_sample(pred, gt, np.ones_like(gt), occ, protocol)["box"]
    assert (box == box[:, :1]).all()  # the same at every step
    return {cells[k] for k in np.flatnonzero(box[:, 0])}


def rect(r0, r1, c0, c1):
    return {(r, c) for r in range(r0, r1 + 1) for c in range(c0, c1 + 1)}


def test_box_has_32_cells_rows_97_104_cols_98_101():
    assert len(BOX_CELLS) == 32
    assert {tuple(c) for c in BOX_CELLS.tolist()} == rect(97, 104, 98, 101)


def test_box_at_origin_in_both_stored_layouts():
    assert hit_cells("uniad") == rect(97, 104, 98, 101)
    assert hit_cells("stp3") == rect(95, 102, 98, 101)  # rows reversed, columns the same way


def test_one_millimetre_lateral_offset_moves_the_box_under_one_protocol_only():
    # +1 mm right: UniAD truncates 98.002 -> 98 (no move); ST-P3 negates x: 97.998 -> 97, i.e. one stored
    # column to the right after its flip.
    assert hit_cells("uniad", (0.001, 0.0)) == rect(97, 104, 98, 101)
    assert hit_cells("stp3", (0.001, 0.0)) == rect(95, 102, 99, 102)
    # -1 mm: the other way round
    assert hit_cells("uniad", (-0.001, 0.0)) == rect(97, 104, 97, 100)
    assert hit_cells("stp3", (-0.001, 0.0)) == rect(95, 102, 98, 101)
    # and through the full scores: an object in stored column 102 only
    dense = maps()
    dense[0, :, 90:110, 102] = True
    pred = np.tile([0.001, 0.0], (6, 1))
    assert run(pred, dense, "uniad")["per_step"]["box_collision"] == [0.0] * 6
    assert run(pred, dense, "stp3")["per_step"]["box_collision"] == [1.0] * 6
    assert run(pred, dense, "stp3")["collision"]["avg"] == pytest.approx(100.0)


def test_box_moves_on_the_half_metre_lattice():
    assert hit_cells("uniad", (0.0, 0.49)) == rect(97, 104, 98, 101)
    assert hit_cells("uniad", (0.0, 0.5)) == rect(98, 105, 98, 101)
    assert hit_cells("uniad", (0.0, -0.001)) == rect(96, 103, 98, 101)


def test_gt_collision_steps_are_not_counted_and_the_sample_stays():
    dense = maps(2)
    gt = np.tile([0.0, 10.0], (6, 1))
    dense[0, 2, 120, 100] = True  # under the GT box at step 2 (rows 117-124)
    dense[0, 2, 99, 99] = True  # under the predicted box (and point, cell 99, 99) at step 2
    dense[0, 4, 99, 99] = True  # under the predicted box and point at step 4 only
    pred = np.zeros((2, 6, 2))
    out = run(pred, dense, "uniad", gt=gt)
    assert out["per_step"]["box_collision"] == [0.0, 0.0, 0.0, 0.0, 0.5, 0.0]
    assert out["gt_collision_samples"] == 1
    assert out["num_samples"] == 2
    # the point test excludes the same steps
    assert out["per_step"]["point_collision"] == [0.0, 0.0, 0.0, 0.0, 0.5, 0.0]


def test_masked_steps_count_zero_error_and_stay_in_the_denominator():
    gt = np.zeros((2, 6, 2))
    pred = np.zeros((2, 6, 2))
    pred[:, :, 0] = 3.0
    pred[:, :, 1] = 4.0  # 5 m error everywhere
    mask = np.ones((2, 6, 2), np.float32)
    mask[0, 4:] = 0.0  # sample 0 ends after step 3
    mask[1, 5, 1] = 0.0  # only y masked: sqrt(3^2) = 3
    out = run(pred, maps(2), "uniad", gt=gt, mask=mask)
    assert out["per_step"]["l2"] == pytest.approx([5, 5, 5, 5, 2.5, 1.5])
    assert out["l2"]["3s"] == pytest.approx(1.5)
    stp3 = run(pred, maps(2), "stp3", gt=gt, mask=mask)
    assert stp3["l2"]["3s"] == pytest.approx((5 * 4 + 2.5 + 1.5) / 6)
    assert stp3["l2"]["1s"] == pytest.approx(5.0)


def test_horizon_aggregation_of_the_two_protocols():
    pred = np.zeros((1, 6, 2))
    pred[0, :, 1] = np.arange(1, 7)  # L2 of step t is t + 1
    for protocol, expected in (("uniad", {"1s": 2, "2s": 4, "3s": 6}), ("stp3", {"1s": 1.5, "2s": 2.5, "3s": 3.5})):
        out = run(pred, maps(), protocol, gt=np.zeros((6, 2)))
        assert out["l2"]["1s"] == pytest.approx(expected["1s"])
        assert out["l2"]["2s"] == pytest.approx(expected["2s"])
        assert out["l2"]["3s"] == pytest.approx(expected["3s"])
        assert out["l2"]["avg"] == pytest.approx(sum(expected.values()) / 3)


def test_points_beyond_the_grid_clip_for_the_box_and_skip_for_the_point_test():
    dense = maps()
    dense[0, :, 199, 90:110] = True  # the last row ahead, 49.75 m
    dense[0, :, 0:3, 99] = True
    pred = np.tile([0.0, 60.0], (6, 1))
    out = run(pred, dense, "uniad", gt=np.zeros((6, 2)))
    assert out["per_step"]["box_collision"] == [1.0] * 6  # clipped onto the border row
    assert out["per_step"]["point_collision"] == [0.0] * 6  # row 219: skipped, not clipped
    inside = run(np.tile([0.0, 49.8], (6, 1)), dense, "uniad", gt=np.zeros((6, 2)))
    assert inside["per_step"]["point_collision"] == [1.0] * 6
    # truncation toward zero: -0.7 cells becomes row 0, inside the grid
    behind = run(np.tile([0.0, -50.1], (6, 1)), dense, "uniad", gt=np.tile([0.0, 40.0], (6, 1)))
    assert behind["per_step"]["point_collision"] == [1.0] * 6


def _gt(n=3, steps=6, seed=0):
    rng = np.random.default_rng(seed)
    traj = rng.normal(0, 3, (n, steps, 2)).astype(np.float32)
    mask = np.ones((n, steps, 2), np.float32)
    dense = rng.random((n, steps, 200, 200)) < 0.02
    return [f"tok{i}" for i in range(n)], traj, mask, dense


def test_seven_step_gt_drops_its_first_step(tmp_path):
    from llavida_core.evaluation import load_gt

    tokens, traj7, mask7, dense7 = _gt(steps=7)
    np.savez(tmp_path / "seven.npz", tokens=np.array(tokens), traj=traj7, traj_mask=mask7,
             occ_uniad=packed(dense7), occ_stp3=packed(dense7))
    np.savez(tmp_path / "six.npz", tokens=np.array(tokens), traj=traj7[:, 1:], traj_mask=mask7[:, 1:],
             occ_uniad=packed(dense7[:, 1:]), occ_stp3=packed(dense7[:, 1:]))
    seven, six = load_gt(tmp_path / "seven.npz"), load_gt(tmp_path / "six.npz")
    assert seven.traj.shape == (3, 6, 2)
    np.testing.assert_array_equal(seven.traj, six.traj)
    np.testing.assert_array_equal(seven.occ["stp3"], six.occ["stp3"])
    preds = {t: np.asarray(six.traj[i]) + 0.3 for i, t in enumerate(tokens)}
    a, b = evaluate(preds, seven), evaluate(preds, six)
    for protocol in ("stp3", "uniad"):
        assert a[protocol].pop("occupancy") == "llavida:" + tmp_path.name + "/seven.npz"
        b[protocol].pop("occupancy")
        assert a[protocol] == b[protocol]


def test_extra_prediction_tokens_are_ignored_and_counted():
    tokens, traj, mask, dense = _gt()
    gt = GroundTruth(tokens, traj, mask, {"stp3": packed(dense), "uniad": packed(dense)},
                     {"stp3": "test", "uniad": "test"})
    preds = {t: traj[i] + 0.5 for i, t in enumerate(tokens)}
    base = evaluate(preds, gt)
    extra = evaluate({**preds, "other": np.zeros((6, 2)), "bad-shape": np.zeros(7)}, gt)
    assert extra["coverage"]["extra_tokens"] == 2
    assert base["coverage"]["extra_tokens"] == 0
    assert extra["stp3"] == base["stp3"] and extra["uniad"] == base["uniad"]
