"""The answer parser as the evaluator uses it (hypothesis), and meta-action accuracy."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from llavida_core.answer import LATERAL, LONGITUDINAL, format_answer, parse_answer
from llavida_core.evaluation import meta_action_accuracy
from llavida_core.evaluation.loaders import coerce_prediction

pieces = st.sampled_from(["### 3-second trajectory:", "### Correct action:", "[", "]", "(", ")", ",", " ",
                          "1.25", "-3.5", "nan", "1e400", "<think>", "</think>", "['STRAIGHT', 'MAINTAIN']",
                          "(0.00, 1.00)", "\n"])
texts = st.one_of(st.text(max_size=200), st.lists(pieces, max_size=40).map("".join))


@settings(max_examples=300, deadline=None)
@given(texts)
def test_parser_never_raises_and_gives_a_reason_on_failure(text):
    parsed = parse_answer(text)
    if parsed.trajectory is None:
        assert isinstance(parsed.reason, str) and parsed.reason
        traj, _, reason = coerce_prediction("tok", parsed)
        assert traj is None and reason == parsed.reason
    else:
        assert parsed.reason is None
        assert parsed.trajectory.shape == (6, 2) and np.isfinite(parsed.trajectory).all()


finite = st.floats(-99, 99, allow_nan=False).map(lambda v: round(v, 2))
actions = st.lists(st.tuples(st.sampled_from(LATERAL), st.sampled_from(LONGITUDINAL)), min_size=3, max_size=3)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(finite, finite), min_size=6, max_size=6), actions, st.booleans())
def test_formatted_answers_round_trip(points, acts, direct):
    text = format_answer(np.array(points), acts, prediction="car at (1.00, 2.00)", reasoning="go", direct=direct)
    parsed = parse_answer(text)
    np.testing.assert_allclose(parsed.trajectory, np.array(points), atol=1e-9)
    assert parsed.meta_actions == [tuple(a) for a in acts]


def test_meta_action_accuracy_per_interval_and_cumulative():
    gt = [[["STRAIGHT", "MAINTAIN"], ["VEER_LEFT", "DECELERATE"], ["TURN_LEFT", "BRAKE_TO_STOP"]]] * 4
    pred = [
        gt[0],  # all correct
        [["STRAIGHT", "MAINTAIN"], ["STRAIGHT", "DECELERATE"], ["TURN_LEFT", "BRAKE_TO_STOP"]],  # lateral 2 s wrong
        [["VEER_RIGHT", "ACCELERATE"], ["VEER_LEFT", "DECELERATE"], ["TURN_LEFT", "BRAKE_TO_STOP"]],  # 1 s wrong
        None,  # unparsed action list: wrong everywhere
    ]
    out = meta_action_accuracy(pred, gt)
    assert out["num_samples"] == 4
    assert out["lateral"]["per_interval"] == {"1s": 50.0, "2s": 50.0, "3s": 75.0}
    assert out["lateral"]["cumulative"] == {"1s": 50.0, "2s": 25.0, "3s": 25.0}
    assert out["longitudinal"]["per_interval"] == {"1s": 50.0, "2s": 75.0, "3s": 75.0}
    assert out["longitudinal"]["cumulative"] == {"1s": 50.0, "2s": 50.0, "3s": 50.0}
    with pytest.raises(ValueError):
        meta_action_accuracy([], np.zeros((0, 3, 2), str))
