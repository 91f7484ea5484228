"""The vectorised occupancy rasteriser against docs/metrics.md "Making the maps" and a brute-force reference."""

import math

import numpy as np
import pytest

from llavida_core.data import occupancy as occ


def brute_force(centres, widths, lengths, yaws):
    """Every cell centre of the grid tested against every box: the definition, without windows."""
    c = occ.cell_centres()
    xs, ys = np.meshgrid(c, c)  # rows = y (forward), columns = x (right)
    out = np.zeros((200, 200), dtype=bool)
    for (x, y), w, l, yaw in zip(centres, widths, lengths, yaws):
        hx, hy = -math.sin(yaw), math.cos(yaw)
        dx, dy = xs - x, ys - y
        along = dx * hx + dy * hy
        across = dx * hy - dy * hx
        out |= (np.abs(along) <= l / 2) & (np.abs(across) <= w / 2)
    return out


def test_axis_aligned_car_cells():
    # a 2 m wide, 4.6 m long car facing forward, centred 10.1 m ahead and 3.1 m to the right
    maps = occ.rasterise([0], [[3.1, 10.1]], [2.0], [4.6], [0.0], n_maps=1)[0]
    rows, cols = np.nonzero(maps)
    # columns j with |(-49.75 + 0.5 j) - 3.1| <= 1.0: x in [2.1, 4.1] -> centres 2.25..3.75 -> j 104..107
    assert sorted(set(cols)) == [104, 105, 106, 107]
    # rows i with |(-49.75 + 0.5 i) - 10.1| <= 2.3: y in [7.8, 12.4] -> centres 8.25..12.25 -> i 116..124
    assert sorted(set(rows)) == list(range(116, 125))
    assert maps.sum() == 4 * 9


def test_yaw_turns_the_footprint():
    # the same car turned 90 deg (facing left): its length now runs along x
    maps = occ.rasterise([0], [[0.0, 20.0]], [2.0], [4.6], [math.pi / 2], n_maps=1)[0]
    rows, cols = np.nonzero(maps)
    assert (cols.max() - cols.min() + 1) > (rows.max() - rows.min() + 1)
    np.testing.assert_array_equal(maps, brute_force([[0.0, 20.0]], [2.0], [4.6], [math.pi / 2]))


def test_random_boxes_match_brute_force():
    rng = np.random.default_rng(0)
    n = 40
    centres = rng.uniform(-55, 55, size=(n, 2))  # some off the grid, some across its edge
    widths, lengths = rng.uniform(0.5, 3.0, n), rng.uniform(0.5, 14.0, n)
    yaws = rng.uniform(-math.pi, math.pi, n)
    index = rng.integers(0, 3, n)
    maps = occ.rasterise(index, centres, widths, lengths, yaws, n_maps=3)
    for m in range(3):
        sel = index == m
        np.testing.assert_array_equal(maps[m], brute_force(centres[sel], widths[sel], lengths[sel], yaws[sel]))


def test_off_grid_box_is_dropped_and_empty_input():
    assert not occ.rasterise([0], [[80.0, 0.0]], [2.0], [4.0], [0.0], n_maps=1).any()
    assert occ.rasterise([], np.zeros((0, 2)), [], [], [], n_maps=2).shape == (2, 200, 200)


def test_stp3_layout_reverses_rows_and_packing_round_trips():
    maps = occ.rasterise([0], [[0.0, 40.0]], [2.0], [2.0], [0.0], n_maps=1)
    stp3 = occ.to_stp3_layout(maps)
    rows_u = set(np.nonzero(maps[0])[0])
    rows_s = set(np.nonzero(stp3[0])[0])
    assert rows_s == {199 - r for r in rows_u}
    # 40 m ahead is near the top of the image-like ST-P3 map (row 0 = 50 m ahead)
    assert max(rows_s) < 25
    packed = occ.pack(maps)
    assert packed.shape == (1, 200, 25) and packed.dtype == np.uint8
    np.testing.assert_array_equal(occ.unpack(packed), maps)


@pytest.mark.parametrize("category,uniad,stp3", [("vehicle.car", True, True), ("human.pedestrian.adult", False, True),
                                                  ("movable_object.barrier", False, False)])
def test_categories_per_protocol(category, uniad, stp3):
    assert occ.category_mask([category], occ.UNIAD_PREFIXES)[0] == uniad
    assert occ.category_mask([category], occ.STP3_PREFIXES)[0] == stp3
