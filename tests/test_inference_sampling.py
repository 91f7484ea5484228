"""Shared-prefix sampling: one prefill expanded K ways gives the naive sampler's samples (float64, seeded)."""

from __future__ import annotations

import pytest
from inference_fixtures import loaded_and_items


@pytest.fixture
def qwen64():
    loaded, items = loaded_and_items("qwen25vl", "float64")
    yield loaded, items
    loaded_and_items("qwen25vl", "float32")


@pytest.mark.parametrize("batch_size,temperature,top_p", [(1, 1.0, 1.0), (2, 0.7, 0.9)])
def test_same_samples_as_generate_float64(qwen64, batch_size, temperature, top_p):
    from llavida_core.inference import sampling as fast
    from llavida_core.training import sampling as naive

    loaded, items = qwen64
    args = (loaded, items, 4, temperature, 10, 3)
    want = naive.sample_answers(*args, batch_size=batch_size, top_p=top_p, prefix="P:")
    got = fast.sample_answers(*args, batch_size=batch_size, top_p=top_p, prefix="P:")
    assert got == want
    assert len(got) == 2 and all(len(s) == 4 for s in got)
    assert len({t for s in got for t in s}) > 1  # really sampled, not one repeated answer
    other_seed = fast.sample_answers(loaded, items, 4, temperature, 10, 4, batch_size=batch_size, top_p=top_p,
                                     prefix="P:")
    assert other_seed != got


def test_greedy_answers_drop_in(qwen64):
    from llavida_core.inference import sampling as fast
    from llavida_core.training import sampling as naive

    loaded, items = qwen64
    assert fast.greedy_answers(loaded, items, 8, batch_size=2) == naive.greedy_answers(loaded, items, 8, batch_size=2)


def test_same_signature_as_the_training_sampler():
    import inspect

    from llavida_core.inference import sampling as fast
    from llavida_core.training import sampling as naive

    for name in ("sample_answers", "greedy_answers"):
        ours = inspect.signature(getattr(fast, name)).parameters
        theirs = inspect.signature(getattr(naive, name)).parameters
        assert list(theirs) == [p for p in ours if p in theirs]  # theirs, in order, plus optional extras
        assert all(ours[p].default is inspect.Parameter.empty or p not in theirs
                   or ours[p].default == theirs[p].default for p in ours)


def test_shards_of_the_batches_merge_into_the_one_process_samples(qwen64):
    """pairs sampling over N processes: each takes every N-th batch (with its one-process seed)."""
    from llavida_core.inference import sampling as fast

    loaded, items = qwen64
    whole = fast.sample_answers(loaded, items, 3, 1.0, 8, 5, batch_size=1)
    parts = [fast.sample_answers(loaded, items, 3, 1.0, 8, 5, batch_size=1, shard=(r, 2)) for r in (0, 1)]
    assert parts[0][1] is None and parts[1][0] is None
    assert [parts[0][0], parts[1][1]] == whole
    greedy = [fast.greedy_answers(loaded, items, 8, batch_size=1, shard=(r, 2)) for r in (0, 1)]
    assert [greedy[0][0], greedy[1][1]] == fast.greedy_answers(loaded, items, 8, batch_size=1)
