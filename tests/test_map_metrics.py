"""Map metrics on constructed inputs: CCR against a transcription of BEV-Planner's code, DAC's corner rule,
each PDMS part, and the boundary extraction against shapely on a hand-made map."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from llavida_core.evaluation import curb, pdms

# --- BEV-Planner's evaluate_single_coll, transcribed with torch as the reference runs it (skimage's polygon
# replaced by the same pixel-centre rule for this axis-aligned box).


def _reference_single_coll(traj: torch.Tensor, segmentation: torch.Tensor) -> np.ndarray:
    H, W = 4.084, 1.85
    dx = torch.Tensor([0.1, 0.1])
    bx = torch.Tensor([-50.0 + 0.05, -50.0 + 0.05])
    pts = np.array([[-H / 2. + 0.5 + 0.985793, W / 2.], [H / 2. + 0.5 + 0.985793, W / 2.],
                    [H / 2. + 0.5 + 0.985793, -W / 2.], [-H / 2. + 0.5 + 0.985793, -W / 2.]])
    pts = (pts - bx.numpy()) / dx.numpy()
    pts[:, [0, 1]] = pts[:, [1, 0]]
    r_lo, r_hi = pts[:, 1].min(), pts[:, 1].max()
    c_lo, c_hi = pts[:, 0].min(), pts[:, 0].max()
    rr, cc = np.meshgrid(np.arange(np.ceil(r_lo), np.floor(r_hi) + 1), np.arange(np.ceil(c_lo), np.floor(c_hi) + 1),
                         indexing="ij")
    rc = np.stack([rr.ravel(), cc.ravel()], -1).astype(np.int64)
    rc_ori = rc + (bx.numpy() / dx.numpy())
    traj_with_ego = torch.cat([traj.new_zeros(1, 2), traj], 0)
    rc_yaw = []
    for i in range(traj.size(0)):
        delta = traj_with_ego[i + 1] - traj_with_ego[i]
        cur = torch.atan2(*delta[[1, 0]])
        if delta.norm() < 1:
            cur = 0
        angle = -torch.tensor(cur) if not torch.is_tensor(cur) else -cur.clone()
        rot = torch.Tensor([[torch.cos(angle), -torch.sin(angle)], [torch.sin(angle), torch.cos(angle)]])
        tmp = rc_ori @ rot.numpy() - (bx.numpy() / dx.numpy())
        rc_yaw.append(tmp.round().astype(np.int64))
    rc_yaw = np.stack(rc_yaw)
    trajs = (traj.view(-1, 1, 2) / dx).numpy() + rc_yaw
    r = np.clip(trajs[:, :, 0].astype(np.int32), 0, 999)
    c = np.clip(trajs[:, :, 1].astype(np.int32), 0, 999)
    return np.array([bool(segmentation[t, c[t], r[t]].any()) for t in range(traj.size(0))])


def test_box_hits_match_the_reference_case_for_case():
    rng = np.random.default_rng(0)
    checked = hits = 0
    for _ in range(60):
        raster = np.zeros((1000, 1000), dtype=np.uint8)
        for _ in range(4):  # random boundary lines near the ego
            a, b = rng.uniform(380, 620, 2), rng.uniform(380, 620, 2)
            n = 200
            xs = np.linspace(a[0], b[0], n).astype(int)
            ys = np.linspace(a[1], b[1], n).astype(int)
            raster[ys, xs] = 1
        speed = rng.uniform(0, 12)
        yaw = rng.uniform(-0.6, 0.6)
        steps = np.cumsum(np.stack([np.cos(yaw + rng.normal(0, .1, 6)), np.sin(yaw + rng.normal(0, .1, 6))], -1)
                          * speed * 0.5, axis=0).astype(np.float32)
        ours = curb.box_hits(steps, raster)
        ref = _reference_single_coll(torch.from_numpy(steps), torch.from_numpy(np.repeat(raster[None], 6, 0)))
        assert ours.tolist() == ref.tolist()
        checked += 6
        hits += int(ours.sum())
    assert 0 < hits < checked  # both outcomes were exercised


def _straight_road_raster(left_x: float = -1.75, right_x: float = 1.75 + 3.5):
    """A road along +y in BEV from x = left_x to x = right_x, its two edges as boundary lines."""
    ys = np.linspace(-51.0, 51.0, 50)
    return curb.boundary_raster([np.stack([np.full_like(ys, left_x), ys], -1),
                                 np.stack([np.full_like(ys, right_x), ys], -1)])


def _drive(lateral: list[float], speed: float = 8.0) -> np.ndarray:
    y = np.arange(1, 7) * 0.5 * speed
    return np.stack([np.asarray(lateral, float), y], -1)


def test_ccr_counts_a_plan_leaving_the_road_from_its_horizon_on():
    raster = _straight_road_raster(left_x=-3.0, right_x=3.0)
    gt = _drive([0.0] * 6)
    # the box (half width 0.925 m) crosses x = -3.0 at 2 s (step 4) and stays across: 1 m off at 2 s
    pred = _drive([0.0, 0.0, -0.5, -2.6, -3.0, -3.0])
    steps = curb.curb_steps(pred, gt, raster)
    assert steps.tolist() == [False, False, False, True, True, True]
    rate = curb.ccr(steps[None])
    assert rate["1s"] == 0.0 and rate["2s"] == 100.0 and rate["3s"] == 100.0
    assert rate["avg"] == pytest.approx(200.0 / 3)


def test_ccr_excludes_steps_where_the_gt_also_hits():
    raster = _straight_road_raster(left_x=-3.0, right_x=3.0)
    crossing = _drive([0.0, -1.0, -2.5, -3.0, -3.2, -3.2])
    assert curb.curb_steps(crossing, crossing, raster).sum() == 0
    assert curb.curb_steps(crossing, _drive([0.0] * 6), raster).sum() > 0


def test_ccr_heading_is_zero_for_short_deltas():
    # a line across the reference x axis 3.15 m ahead: a box along x reaches it (its front is 3.53 m ahead)
    raster = np.zeros((1000, 1000), np.uint8)
    raster[:, 531] = 1
    slow = np.stack([np.zeros(6), 0.8 * np.arange(1, 7)], -1).astype(np.float32)  # sideways, < 1 m a step
    fast = np.stack([np.zeros(6), 1.2 * np.arange(1, 7)], -1).astype(np.float32)
    assert curb.box_hits(slow, raster).all()  # heading 0: the box still points along x
    assert not curb.box_hits(fast, raster).any()  # heading 90 degrees: the box points along y


def _road(y_end: float):
    return [(np.array([[-3.0, -60.0], [3.0, -60.0], [3.0, y_end], [-3.0, y_end], [-3.0, -60.0]]), [])]


def test_dac_corner_rule():
    centre = _drive([0.0] * 6)  # last waypoint at y = 24: the box's front corners at y = 24 + 0.5 + 2.042
    assert pdms.compliant(centre, pdms.drivable_geometry(_road(60.0)))
    # the waypoint and the box centre are on the road, the front corners are not
    assert not pdms.compliant(centre, pdms.drivable_geometry(_road(26.3)))
    assert pdms.compliant(centre, pdms.drivable_geometry(_road(26.6)))
    assert not pdms.compliant(centre, pdms.drivable_geometry([]))


def _empty_occupancy(n: int) -> np.ndarray:
    return np.zeros((n, 6, 200, 25), dtype=np.uint8)


def _occupy(packed: np.ndarray, i: int, step: int, x: float, y: float) -> None:
    row, col = int((y + 50) / 0.5), int((x + 50) / 0.5)
    dense = np.unpackbits(packed[i, step], axis=-1)
    dense[max(row - 2, 0):row + 3, max(col - 2, 0):col + 3] = 1
    packed[i, step] = np.packbits(dense, axis=-1)


def test_pdms_parts_on_constructed_cases():
    gt = np.stack([_drive([0.0] * 6)] * 4)
    pred = gt.copy()
    pred[1, :, 0] = 0.0
    pred[2] = _drive([0.0] * 6, speed=4.0)  # half the progress
    pred[3] = np.zeros((6, 2))  # stands still
    packed = _empty_occupancy(4)
    _occupy(packed, 1, 3, 0.0, 16.0)  # an object where sample 1 is at 2 s... and the GT too
    _occupy(packed, 0, 5, 5.0, 50.0)  # far from every plan
    mask = np.ones((4, 6, 2))
    parts = pdms.pdms_parts(pred, gt, mask, packed, dac=np.ones(4))
    assert parts["nc"].tolist() == [1.0, 1.0, 1.0, 1.0]  # the GT collides there too: not the plan's fault
    assert parts["ep"] == pytest.approx([1.0, 1.0, 0.5, 0.0])
    assert parts["c"].tolist() == [1.0, 1.0, 1.0, 1.0]
    # an object ahead of sample 2's plan only: it collides at 1.5 s
    packed2 = _empty_occupancy(4)
    _occupy(packed2, 2, 2, 0.0, 6.5)
    parts2 = pdms.pdms_parts(pred, gt, mask, packed2, dac=np.ones(4))
    assert parts2["nc"].tolist() == [1.0, 1.0, 0.0, 1.0]
    assert parts2["pdms"][2] == 0.0
    # a plan braking to a stop short of an object: no collision, but at its speed of 1.5 s it would meet
    # the object 1 s later (time to collision)
    braking = np.stack([np.zeros(6), np.array([4.0, 8.0, 12.0, 14.0, 15.0, 15.0])], -1)[None]
    packed3 = _empty_occupancy(1)
    _occupy(packed3, 0, 4, 0.0, 19.5)
    assert pdms.no_collision(braking, braking * 0, packed3)[0] == 1.0
    assert pdms.time_to_collision(braking, braking * 0, packed3)[0] == 0.0
    assert pdms.time_to_collision(braking * [1, 0.5], braking * 0, packed3)[0] == 1.0
    dac0 = pdms.pdms_parts(pred, gt, mask, packed, dac=np.array([0.0, 1, 1, 1]))
    assert dac0["pdms"][0] == 0.0 and dac0["pdms"][1] == pytest.approx(1.0)


def test_comfort_refuses_a_violent_plan():
    smooth = _drive([0.0] * 6)[None]
    jerky = _drive([0.0, 1.5, -1.5, 1.5, -1.5, 0.0])[None]
    brake = np.stack([np.zeros(6), np.array([4.0, 6.0, 6.0, 6.0, 6.0, 6.0])], -1)[None]
    assert pdms.comfortable(smooth)[0] == 1.0
    assert pdms.comfortable(jerky)[0] == 0.0
    assert pdms.comfortable(brake)[0] == 0.0


def test_map_gt_round_trip_and_block(tmp_path):
    from llavida_core.data.npz import save_arrays
    from llavida_core.evaluation import map_gt, map_metrics

    ys = np.linspace(-51.0, 51.0, 40)
    edges = [np.stack([np.full_like(ys, -3.0), ys], -1), np.stack([np.full_like(ys, 3.0), ys], -1)]
    road = (np.array([[-3.0, -60.0], [3.0, -60.0], [3.0, 60.0], [-3.0, 60.0], [-3.0, -60.0]]),
            [np.array([[-1.0, 30.0], [1.0, 30.0], [1.0, 35.0], [-1.0, 35.0], [-1.0, 30.0]])])
    arrays = map_gt.pack(["a", "b", "c"], [(edges, [road]), None, (edges, [road])])
    save_arrays(map_gt.map_path(tmp_path, "val"), arrays)
    loaded = map_gt.load_map_gt(tmp_path, "val", ["c", "a", "b"])
    assert loaded.has_map.tolist() == [True, True, False]
    assert loaded.boundary[0].shape == (2, 20, 2) and loaded.boundary[2].shape == (0, 20, 2)
    assert len(loaded.drivable[0]) == 1 and len(loaded.drivable[0][0][1]) == 1  # one polygon, one hole
    gt = np.stack([_drive([0.0] * 6)] * 3)
    pred = np.stack([_drive([0.0] * 6), _drive([0.0] * 6), _drive([0.0, 0.0, -1.0, -2.6, -3.0, -3.0])])
    values = map_metrics.map_values(pred, gt, np.ones((3, 6, 2)), _empty_occupancy(3), loaded, np.arange(3))
    assert values["scored"].tolist() == [True, True, False]
    block = map_metrics.map_block(values)
    assert block["samples"] == 2 and block["ccr"]["1s"] == 0.0 and block["ccr"]["3s"] == 0.0
    # sample "c" leaves the road: scored where it has a map (row 0 is "c")
    values = map_metrics.map_values(pred[::-1], gt, np.ones((3, 6, 2)), _empty_occupancy(3), loaded, np.arange(3))
    block = map_metrics.map_block(values)
    assert block["ccr"]["3s"] == 50.0 and block["dac"] == 50.0
    assert map_gt.load_map_gt(tmp_path / "none", "val", ["a"]) is None
    assert map_metrics.map_block({"scored": np.zeros(1, bool), "index": np.zeros(0, int)}) == {"status": "no map"}


def test_map_gt_refuses_a_damaged_file(tmp_path):
    from llavida_core.data.npz import save_arrays
    from llavida_core.errors import UserError
    from llavida_core.evaluation import map_gt

    arrays = map_gt.pack(["a"], [([np.array([[0.0, 0.0], [0.0, 10.0]])], [])])
    arrays["boundary_offsets"] = np.array([0, 5], dtype=np.int64)
    save_arrays(map_gt.map_path(tmp_path, "val"), arrays)
    with pytest.raises(UserError, match="boundary_offsets"):
        map_gt.load_map_gt(tmp_path, "val", ["a"])
    arrays = map_gt.pack(["a"], [([np.array([[0.0, 0.0], [0.0, 10.0]])], [])])
    save_arrays(map_gt.map_path(tmp_path, "val"), arrays)
    with pytest.raises(UserError, match="no map GT for sample b"):
        map_gt.load_map_gt(tmp_path, "val", ["b"])


def _answer(traj):
    from llavida_core.answer import ParsedAnswer

    return ParsedAnswer(trajectory=np.asarray(traj, dtype=np.float64), meta_actions=None, reason=None)


def _road_map():
    from llavida_core.evaluation import map_gt
    from llavida_core.evaluation.map_metrics import MapGT, SampleMap

    ys = np.linspace(-51.0, 51.0, 40)
    edges = [np.stack([np.full_like(ys, -3.0), ys], -1), np.stack([np.full_like(ys, 3.0), ys], -1)]
    road = (np.array([[-3.0, -60.0], [3.0, -60.0], [3.0, 60.0], [-3.0, 60.0], [-3.0, -60.0]]), [])
    packed = map_gt.pack(["a"], [(edges, [road])])
    gt = MapGT(has_map=packed["has_map"], boundary=[packed["boundary"]], drivable=[[road]])
    return SampleMap.of(gt, 0)


def test_map_rewards_prefer_the_plan_on_the_road():
    from llavida_core.map_rewards import DrivableReward, PDMSReward
    from llavida_core.reward import Target

    on_road = _drive([0.0] * 6)
    off_road = on_road + [4.0, 0.0]  # the same plan shifted 4 m sideways, over the curb
    target = Target(on_road, np.ones((6, 2)), {}, {"uniad": _empty_occupancy(1)[0]}, _road_map())
    drivable, score_pdms = DrivableReward(), PDMSReward()
    assert drivable.score(_answer(on_road), target) == 0.0
    assert drivable.score(_answer(off_road), target) < -0.4
    assert score_pdms.score(_answer(on_road), target) == pytest.approx(1.0)
    assert score_pdms.score(_answer(off_road), target) == 0.0  # DAC 0
    from llavida_core.answer import ParsedAnswer

    assert drivable.score(ParsedAnswer(trajectory=None, meta_actions=None, reason="x"), target) is None


def test_worst_ccr_plot_picks_the_most_boundary_steps(tmp_path):
    from llavida_core.evaluation import map_plot

    curb = np.zeros((4, 6), bool)
    curb[1, 3:] = True
    curb[2, 5] = True
    l2 = np.array([0.1, 0.2, 5.0, 9.0])
    assert map_plot.worst_samples(curb, l2).tolist() == [1, 2]  # only plans that touch it, most steps first
    road = (np.array([[-3.0, -60.0], [3.0, -60.0], [3.0, 60.0], [-3.0, 60.0], [-3.0, -60.0]]), [])
    ys = np.linspace(-50, 50, 20)
    lines = np.stack([np.stack([np.full_like(ys, x), ys], -1) for x in (-3.0, 3.0)]).astype(np.float32)
    pred = np.stack([_drive([0.0] * 6)] * 4)
    path = tmp_path / "worst.png"
    assert map_plot.plot_worst_ccr(path, "SFT", list("abcd"), pred, pred, curb, [lines] * 4, [[road]] * 4)
    assert path.stat().st_size > 5000
    assert not map_plot.plot_worst_ccr(tmp_path / "none.png", "SFT", list("abcd"), pred, pred,
                                       np.zeros((4, 6), bool), [lines] * 4, [[road]] * 4)
    assert not (tmp_path / "none.png").exists()
