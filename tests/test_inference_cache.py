"""Prefix KV cache: logits and greedy outputs with the cache equal those without (issue 7)."""

from __future__ import annotations

import pytest
from inference_fixtures import BACKBONES, CONSTANT, PER_SAMPLE, _image, loaded_and_items, reference_logits


@pytest.mark.parametrize("name", BACKBONES)
def test_cached_logits_match_full_forward_fp32(name):
    from llavida_core.modelio.engine import PrefixCache, image_token_id, prefill

    loaded, items = loaded_and_items(name)
    cache = PrefixCache(loaded)
    for item in items:
        state = prefill(loaded, [item], prefix_cache=cache)
        ids = item.inputs["input_ids"][0]
        first_image = int((ids == image_token_id(loaded)).nonzero()[0, 0])
        assert 0 < state.prefix_tokens <= first_image  # text only; images always run in the suffix
        diff = (state.logits[0] - reference_logits(loaded, item)).abs().max().item()
        assert diff < 1e-5, diff
    assert (cache.misses, cache.hits) == (1, 1)  # one prefix prefill, reused by the second sample


@pytest.mark.parametrize("name", ("qwen25vl", "internvl"))
def test_schema_first_prefix_covers_the_constant_text(name):
    """With the constant text first, the cached prefix reaches the first image (Qwen: its vision_start)."""
    from llavida_core.modelio.engine import PrefixCache, prefill

    loaded, items = loaded_and_items(name)
    state = prefill(loaded, [items[0]], prefix_cache=PrefixCache(loaded))
    n_const = len(loaded.tokenizer(CONSTANT, add_special_tokens=False)["input_ids"])
    assert state.prefix_tokens >= n_const


@pytest.mark.parametrize("name", BACKBONES)
def test_system_layout_prefix_covers_the_constant_text_on_every_template(name):
    """The constant text as a system turn is cached with every template, LLaVA-NeXT's (images before a turn's
    text, so schema_first caches only the template's header there) included; logits as without the cache."""
    from llavida_core.modelio.engine import PrefixCache, prefill

    loaded, items = loaded_and_items(name)
    n_const = len(loaded.tokenizer(CONSTANT, add_special_tokens=False)["input_ids"])
    cache = PrefixCache(loaded)
    for i, text in enumerate(PER_SAMPLE):
        messages = [{"role": "system", "content": [{"type": "text", "text": CONSTANT}]},
                    {"role": "user", "content": [{"type": "image"}, {"type": "text", "text": text}]}]
        item = loaded.encode(messages, [_image(i)])
        state = prefill(loaded, [item], prefix_cache=cache)
        assert state.prefix_tokens >= n_const
        assert (state.logits[0] - reference_logits(loaded, item)).abs().max().item() < 1e-5
    assert (cache.misses, cache.hits) == (1, 1)
    schema_first = prefill(loaded, [items[0]], prefix_cache=PrefixCache(loaded)).prefix_tokens
    assert (schema_first < n_const) == (name == "llava_next")


def test_batched_prefill_with_middle_padding_matches_each_alone():
    """Two prompts of different length in one batch: pads between prefix and suffix, positions (Qwen's 3-D
    rope included) as each row alone."""
    from llavida_core.modelio.engine import PrefixCache, prefill

    loaded, items = loaded_and_items("qwen25vl")
    lengths = {int(it.inputs["input_ids"].shape[1]) for it in items}
    assert len(lengths) == 2
    state = prefill(loaded, items, prefix_cache=PrefixCache(loaded))
    for j, item in enumerate(items):
        assert (state.logits[j] - reference_logits(loaded, item)).abs().max().item() < 1e-5
    assert state.prompt_tokens == [int(it.inputs["input_ids"].shape[1]) for it in items]


@pytest.mark.parametrize("name", BACKBONES)
def test_greedy_identical_to_generate_float64(name):
    import torch

    from llavida_core.modelio.engine import PrefixCache, generate

    loaded, items = loaded_and_items(name, "float64")
    try:
        cache = PrefixCache(loaded)
        for item in items:
            with torch.no_grad():
                out = loaded.model.generate(**item.inputs, max_new_tokens=12, do_sample=False,
                                            pad_token_id=loaded.pad_token_id)
            want = out[0, item.inputs["input_ids"].shape[1]:].tolist()
            got = generate(loaded, [item], max_new_tokens=12, prefix_cache=cache)
            assert got.tokens[0].tolist()[:len(want)] == want
            assert got.lengths[0] == len(want)
            assert got.prefill_ms > 0 and got.rollout_ms > 0
            uncached = generate(loaded, [item], max_new_tokens=12)
            assert uncached.tokens.tolist() == got.tokens.tolist() and uncached.prefix_tokens == 0
    finally:
        loaded_and_items(name, "float32")


def test_min_new_tokens_forces_length():
    from llavida_core.modelio.engine import generate, stop_token_ids

    loaded, items = loaded_and_items("qwen25vl")
    stop = stop_token_ids(loaded)
    # every token is a "stop" token: without the minimum the row stops after one token
    every = list(range(len(loaded.tokenizer)))
    assert generate(loaded, [items[0]], max_new_tokens=5, stop_ids=every).lengths == [1]
    forced = generate(loaded, [items[0]], max_new_tokens=5, min_new_tokens=5, stop_ids=stop)
    assert forced.lengths == [5] and forced.tokens.shape == (1, 5)
