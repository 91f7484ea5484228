"""The protocol table: each field changes what the metrics compute, as docs/metrics.md's table says."""

import numpy as np
import pytest

from llavida_core.evaluation import metrics, per_sample, protocols


def test_the_table_is_the_documented_one():
    assert protocols.get("stp3") == protocols.Protocol("stp3", negate_x=True, flip_maps=True, cumulative=True)
    assert protocols.get("uniad") == protocols.Protocol("uniad", negate_x=False, flip_maps=False, cumulative=False)
    assert tuple(protocols.BY_NAME) == ("stp3", "uniad") and set(metrics.PROTOCOLS) == set(protocols.BY_NAME)
    with pytest.raises(ValueError, match="unknown protocol 'nope'; known: stp3, uniad"):
        protocols.get("nope")


def test_horizon_rule_point_or_cumulative():
    steps = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    assert [protocols.UNIAD.horizon(steps, k) for k in (1, 3, 5)] == [2.0, 4.0, 6.0]
    assert [protocols.STP3.horizon(steps, k) for k in (1, 3, 5)] == [1.5, 2.5, 3.5]
    assert metrics.horizon_values(steps, "stp3")["avg"] == pytest.approx(2.5)
    values = np.array([steps])
    arrays = {"uniad_l2": values, "stp3_l2": values}
    assert per_sample.sample_avg_l2(arrays, "uniad")[0] == pytest.approx(4.0)
    assert per_sample.sample_avg_l2(arrays, "stp3")[0] == pytest.approx(2.5)


def test_x_negation_and_map_flip_follow_the_table():
    traj = np.array([[1.5, 2.0]])
    assert metrics.protocol_x(traj, "stp3")[0, 0] == -1.5 and metrics.protocol_x(traj, "uniad")[0, 0] == 1.5
    dense = np.zeros((1, 1, metrics.GRID, metrics.GRID), dtype=bool)
    dense[0, 0, 0, 0] = True  # stored cell (0, 0)
    packed = np.packbits(dense, axis=-1)
    rows, cols = np.array([[[0, 199]]]), np.array([[[0, 199]]])
    assert metrics.lookup(packed, rows, cols, "uniad").tolist() == [[[True, False]]]
    assert metrics.lookup(packed, rows, cols, "stp3").tolist() == [[[False, True]]]  # (199, 199) -> stored (0, 0)
