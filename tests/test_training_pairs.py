"""TPO pair construction: reward ranking, drops, the truncation check, the pairs.jsonl writer."""

import json

import numpy as np
import pytest

from llavida_core.answer import format_answer
from llavida_core.errors import UserError
from llavida_core.modelio.samples import Sample
from llavida_core.reward import ComposedReward, L2Reward, Target
from llavida_core.training.pairs import (
    PAIR_FIELDS,
    build_pair,
    choose,
    choose_against,
    read_pairs,
    score_samples,
    summarize,
    survives_truncation,
    truncate_words,
    write_pairs,
)

GT = np.array([[0.0, 1.0 * (i + 1)] for i in range(6)])
MASK = np.ones((6, 2))
L2 = ComposedReward([(L2Reward(), 1.0)])  # the paper's ranking: distance = d
ACTIONS = [("STRAIGHT", "MAINTAIN")] * 3


def answer(offset, reasoning=None):
    return format_answer(GT + np.array([offset, 0.0]), ACTIONS, reasoning=reasoning, direct=reasoning is None)


def sample():
    return Sample(token="tok1", messages=[{"role": "user", "content": [{"type": "image", "view": "CAM_FRONT"},
                                                                      {"type": "text", "text": "plan"}]}],
                  image_paths=["/data/img.jpg"], answer=None,
                  record={"ego_future": GT.tolist(), "ego_future_mask": MASK.tolist()})


def test_scores_are_the_papers_dk_and_unparsed_is_none():
    d = score_samples(L2, [answer(0.5), "nonsense", answer(-2.0)], Target(GT, MASK))
    assert d == [pytest.approx(0.5), None, pytest.approx(2.0)]


def test_choose_argmin_argmax_with_unparsed_worst():
    assert (choose([0.5, None, 2.0]).chosen, choose([0.5, None, 2.0]).rejected) == (0, 1)
    c = choose([0.5, 3.0, 2.0])
    assert (c.chosen, c.rejected, c.drop) == (0, 1, None)
    skip = choose([0.5, None, 2.0], unparsed="skip")
    assert (skip.chosen, skip.rejected) == (0, 2)


@pytest.mark.parametrize("ds, reason", [([None, None], "no_parse"), ([1.0, 1.0, 1.0], "tie")])
def test_drops(ds, reason):
    assert choose(ds).drop == reason


def test_ties_resolve_deterministically_to_first_index():
    c = choose([1.0, 0.2, 0.2, 3.0, 3.0])
    assert (c.chosen, c.rejected) == (1, 3)


def test_build_pair_row_fields():
    texts = [answer(1.0), answer(0.1), "junk"]
    d = score_samples(L2, texts, Target(GT, MASK))
    row, why = build_pair(sample(), texts, d, seed=4)
    assert why is None and tuple(row) == PAIR_FIELDS
    assert row["chosen"] == texts[1] and row["rejected"] == "junk" and row["rejected_d"] is None
    assert row["chosen_d"] == pytest.approx(0.1) and row["k"] == 3 and row["num_parsed"] == 2 and row["seed"] == 4
    assert row["images"] == ["/data/img.jpg"] and row["prompt"][0]["role"] == "user"


def test_truncation_check_drops_pairs_whose_trajectory_would_be_cut():
    long_reasoning = " ".join(["word"] * 120)
    text = answer(0.0, reasoning=long_reasoning)
    assert survives_truncation(text, None)
    assert not survives_truncation(text, 90)  # the official code's 90-word cut drops the trajectory
    assert survives_truncation(answer(0.0), 90)
    assert truncate_words("a b  c", 2) == "a b"
    texts = [text, answer(3.0)]
    row, why = build_pair(sample(), texts, score_samples(L2, texts, Target(GT, MASK)), seed=0,
                          max_answer_words=90)
    assert row is None and why == "truncated"


def test_summary_gap_over_pairs_where_both_parse(tmp_path):
    rows = [{"chosen_d": 0.5, "rejected_d": 2.5}, {"chosen_d": 1.0, "rejected_d": None},
            {"chosen_d": 0.0, "rejected_d": 1.0}]
    s = summarize(rows, {"tie": 2, "no_parse": 1}, prompts=6)
    assert s["count"] == 3 and s["dropped"] == 3 and s["rejected_unparsed"] == 1
    assert s["mean_gap_m"] == pytest.approx(1.5)


def test_pairs_file_round_trip_and_validation(tmp_path):
    texts = [answer(1.0), answer(0.1)]
    row, _ = build_pair(sample(), texts, score_samples(L2, texts, Target(GT, MASK)), seed=1)
    path = tmp_path / "pairs" / "pairs.jsonl"
    write_pairs(path, [row])
    assert read_pairs(path) == [row]
    first = path.read_text().splitlines()[0]
    assert list(json.loads(first)) == list(PAIR_FIELDS)
    bad = tmp_path / "bad.jsonl"
    bad.write_text(json.dumps({"sample_token": "x"}) + "\n")
    with pytest.raises(UserError, match="lacks"):
        read_pairs(bad)


def test_min_gap_drops_near_ties_and_keeps_an_unparsed_rejected():
    assert choose([0.5, 0.7, 0.6], min_gap=0.25).drop == "small_gap"
    c = choose([0.5, 0.9, 0.6], min_gap=0.25)
    assert (c.chosen, c.rejected, c.drop) == (0, 1, None)
    # an unparsed y- is infinitely far (the paper's ranking), unless unparsed answers are skipped
    assert choose([0.5, None, 0.6], min_gap=0.25).rejected == 1
    assert choose([0.5, None, 0.6], min_gap=0.25, unparsed="skip").drop == "small_gap"
    assert choose([0.5, 0.7, 0.6]).drop is None  # off by default


def test_greedy_rejected_pairs_the_best_sample_with_the_greedy_answer():
    # y- is the greedy answer (index K) when the best sample beats it by the gap
    c = choose_against([0.5, 2.0, 0.9], 1.0, min_gap=0.25)
    assert (c.chosen, c.rejected, c.drop) == (0, 3, None)
    assert choose_against([0.9, 2.0], 1.0, min_gap=0.25).drop == "greedy_best"
    assert choose_against([1.0, 2.0], 1.0).drop == "greedy_best"  # no margin at all
    assert choose_against([None, None], 1.0).drop == "no_parse"
    # an unparsed greedy answer is y- under the paper's ranking, skipped with unparsed: skip
    assert choose_against([0.5], None).rejected == 1
    assert choose_against([0.5], None, unparsed="skip").drop == "no_parse"
    texts = [answer(0.5), answer(3.0)]
    row, why = build_pair(sample(), texts, [0.5, 3.0], seed=0, greedy=(answer(1.5), 1.5))
    assert why is None and row["chosen"] == texts[0] and row["rejected"] == answer(1.5)
    assert (row["chosen_d"], row["rejected_d"], row["k"], row["num_parsed"]) == (0.5, 1.5, 2, 2)
