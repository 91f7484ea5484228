"""The answer grammar: formatting, loss spans (docs/data-format.md "Loss spans") and parsing round trips."""

import numpy as np
import pytest

from llavida_core.answer import (
    SPAN_META,
    SPAN_OTHER,
    SPAN_REASONING,
    SPAN_TRAJECTORY,
    answer_spans,
    format_answer,
    format_compact,
    parse_answer,
    token_span_ids,
)

TRAJ = np.array([[0.1, 4.5], [0.25, 9.0], [-0.4, 13.5], [1.0, 18.0], [1.5, 22.5], [2.0, 27.04]])
ACTIONS = [("STRAIGHT", "MAINTAIN"), ("VEER_RIGHT", "MAINTAIN"), ("TURN_RIGHT", "DECELERATE")]


def test_full_answer_matches_the_paper_layout():
    text = format_answer(TRAJ, ACTIONS, prediction="car 1: [(1.00, 2.00)]", reasoning="A clear road.")
    assert text == (
        "<prediction> car 1: [(1.00, 2.00)] </prediction> <think> A clear road. </think>\n\n"
        "### Correct action: [['STRAIGHT', 'MAINTAIN'], ['VEER_RIGHT', 'MAINTAIN'], ['TURN_RIGHT', 'DECELERATE']]\n\n"
        "### 3-second trajectory: [(0.10, 4.50), (0.25, 9.00), (-0.40, 13.50), (1.00, 18.00), (1.50, 22.50), "
        "(2.00, 27.04)]"
    )


def test_direct_answer_starts_with_the_trigger_and_negative_zero_is_zero():
    text = format_answer(np.full((6, 2), -0.001), ACTIONS, direct=True)
    assert text.startswith("### Correct action:")
    assert "-0.00" not in text


def test_round_trip_at_centimetre_precision():
    parsed = parse_answer(format_answer(TRAJ, ACTIONS, reasoning="x"))
    assert parsed.ok and parsed.reason is None
    np.testing.assert_allclose(parsed.trajectory, np.round(TRAJ, 2))
    assert parsed.meta_actions == ACTIONS


def test_spans_cover_reasoning_actions_and_trajectory():
    text = format_answer(TRAJ, ACTIONS, prediction="p", reasoning="r")
    kinds = [(text[s:e], k) for s, e, k in answer_spans(text)]
    assert kinds[0] == ("<prediction> p </prediction>", SPAN_REASONING)
    assert kinds[1] == ("<think> r </think>", SPAN_REASONING)
    assert kinds[2][1] == SPAN_META and kinds[2][0].startswith("[['STRAIGHT'") and kinds[2][0].endswith("]]")
    assert kinds[3][1] == SPAN_TRAJECTORY and kinds[3][0].startswith("[(0.10") and kinds[3][0].endswith(")]")


def test_a_token_takes_the_span_of_its_first_non_space_character():
    text = "### Correct action: [['STRAIGHT', 'MAINTAIN'], ['STRAIGHT', 'MAINTAIN'], ['STRAIGHT', 'MAINTAIN']]"
    bracket = text.index("[")
    inner = text.index(" ", bracket)
    offsets = [(0, 3), (bracket - 1, bracket + 2), (bracket - 1, bracket), (len(text) - 1, len(text)),
               (inner, inner + 1)]
    ids = token_span_ids(text, offsets)
    # "###" is a header (other); " [[" starts with a space but its first visible char is in the list;
    # the lone space after the header is other, a lone space inside the list belongs to the list.
    assert ids.tolist() == [SPAN_OTHER, SPAN_META, SPAN_OTHER, SPAN_META, SPAN_META]


@pytest.mark.parametrize("text,reason", [
    ("no trajectory here", "header"),
    ("### 3-second trajectory: [(1, 2), (3, 4)]", "2 waypoints"),
    ("### 3-second trajectory: (1, 2)", "'['"),
    ("### 3-second trajectory: [(1, 2), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12)", "closed"),
    ("### 3-second trajectory: [(1, 2), (3, x), (5, 6), (7, 8), (9, 10), (11, 12)]", "unexpected"),
])
def test_unparsed_answers_say_why(text, reason):
    parsed = parse_answer(text)
    assert parsed.trajectory is None and reason in parsed.reason


def test_the_first_trajectory_header_wins():
    first = format_answer(TRAJ, ACTIONS, direct=True)
    parsed = parse_answer(first + "\n### 3-second trajectory: [(9, 9)]")
    np.testing.assert_allclose(parsed.trajectory, np.round(TRAJ, 2))


def test_compact_form_round_trips_at_centimetres_and_is_self_identifying():
    text = format_answer(TRAJ, ACTIONS, compact=True, reasoning="r")
    assert text.endswith("### traj-cm: SM,VRM,TRD;10,450;15,450;-65,450;140,450;50,450;50,454")
    parsed = parse_answer(text)
    assert parsed.format == "compact" and parsed.meta_actions == ACTIONS
    np.testing.assert_allclose(parsed.trajectory, np.round(TRAJ, 2), atol=1e-9)
    kinds = {k: text[s:e] for s, e, k in answer_spans(text)}
    assert kinds[SPAN_META] == "SM,VRM,TRD" and kinds[SPAN_TRAJECTORY].startswith("10,450;")


def test_compact_with_five_waypoints_is_unparsed():
    parsed = parse_answer("### traj-cm: SM,SM,SM;1,2;1,2;1,2;1,2;1,2")
    assert parsed.trajectory is None and "6 waypoints" in parsed.reason


def test_compact_without_meta_actions_for_the_ablation():
    text = format_compact(TRAJ, None)
    assert text == "### traj-cm: 10,450;15,450;-65,450;140,450;50,450;50,454"
    parsed = parse_answer(text)
    assert parsed.format == "compact" and parsed.meta_actions is None
    np.testing.assert_allclose(parsed.trajectory, np.round(TRAJ, 2), atol=1e-9)
    spans = [(text[s:e], k) for s, e, k in answer_spans(text)]
    assert spans == [("10,450;15,450;-65,450;140,450;50,450;50,454", SPAN_TRAJECTORY)]
    # malformed codes are not mistaken for a code-less answer
    assert parse_answer("### traj-cm: SM,SM;10,450;15,450;-65,450;140,450;50,450;50,454").trajectory is None


def test_compact_dy_has_three_digits_and_round_trips():
    traj = np.array([[0.0, 0.45], [0.03, 0.5], [0.03, 0.5], [0.03, 10.5], [0.03, 10.0], [0.03, 9.99]])
    text = format_compact(traj, None)
    assert text == "### traj-cm: 0,045;3,005;0,000;0,1000;0,-050;0,-001"
    np.testing.assert_allclose(parse_answer(text).trajectory, traj, atol=1e-9)
    assert parse_answer("### traj-cm: 0,45;3,5;0,0;0,1000;0,-50;0,-1").trajectory.tolist() == traj.tolist()


def test_cm_fixed_writes_fixed_width_steps_then_codes_and_round_trips():
    from llavida_core.answer import format_cm_fixed

    text = format_answer(TRAJ, ACTIONS, compact="cm_fixed")
    assert text == "### traj-cm:+010,+450;+015,+450;-065,+450;+140,+450;+050,+450;+050,+454;SM,VRM,TRD"
    parsed = parse_answer(text)
    assert parsed.format == "cm_fixed" and parsed.meta_actions == ACTIONS
    np.testing.assert_allclose(parsed.trajectory, np.round(TRAJ, 2), atol=1e-9)
    kinds = {k: text[s:e] for s, e, k in answer_spans(text)}
    assert kinds[SPAN_META] == "SM,VRM,TRD" and kinds[SPAN_TRAJECTORY] == text[12:-11]
    # every step has the same width whatever its value; wider values widen, never truncate
    steps = text[12:-11].split(";")
    assert {len(s) for s in steps} == {9}
    big = format_cm_fixed([[12.0, 15.0], [12.0, 30.0]] + [[12.0, 30.0 + k] for k in range(1, 5)], None)
    assert big.startswith("### traj-cm:+1200,+1500;+000,+1500;+000,+100;")
    np.testing.assert_allclose(parse_answer(big).trajectory[:2], [[12.0, 15.0], [12.0, 30.0]])


def test_cm_fixed_without_codes_and_malformed_answers():
    from llavida_core.answer import format_cm_fixed

    bare = format_cm_fixed(TRAJ, None)
    assert bare == "### traj-cm:+010,+450;+015,+450;-065,+450;+140,+450;+050,+450;+050,+454"
    parsed = parse_answer(bare)
    assert parsed.ok and parsed.meta_actions is None
    assert [k for _, _, k in answer_spans(bare)] == [SPAN_TRAJECTORY]
    # five steps, an unsigned step, a step cut short: unparsed, never a shifted trajectory
    assert not parse_answer("### traj-cm: +010,+450;+015,+450;-065,+450;+140,+450;+050,+450;SM,SM,SM").ok
    assert not parse_answer("### traj-cm: +010,+450;15,+450;-065,+450;+140,+450;+050,+450;+050,+454").ok
    assert not parse_answer("### traj-cm: +010,+450;+015,+45;-065,+450;+140,+450;+050,+450;+050,+454").ok
    # a seventh step is not silently dropped
    assert not parse_answer(bare + ";+050,+454").ok
