"""The one engine against transformers' ``generate`` (the oracle, here only): shared-prefix sampling (one
prefill expanded K ways) and greedy decoding give generate's answers (float64, seeded)."""

from __future__ import annotations

import pytest
import torch
from inference_fixtures import loaded_and_items

from llavida_core.backbones.encoding import model_inputs
from llavida_core.modelio.engine import pad_token_id, stop_token_ids
from llavida_core.modelio.generation import batches


def _generate(loaded, items, n: int, **kwargs) -> list[str]:
    batch = model_inputs(loaded.collate(list(items), padding_side="left"))
    with torch.no_grad():
        out = loaded.model.generate(**batch, max_new_tokens=n, pad_token_id=pad_token_id(loaded),
                                    eos_token_id=stop_token_ids(loaded), **kwargs)
    return loaded.tokenizer.batch_decode(out[:, batch["input_ids"].shape[1]:], skip_special_tokens=True)


def reference_samples(loaded, items, k, temperature, n, seed, *, batch_size, top_p, prefix):
    """``generate(num_return_sequences=k)`` per batch, seeded as the engine's sampler."""
    out = []
    for b, idx in batches(len(items), batch_size):
        torch.manual_seed(seed * 1_000_003 + b)
        texts = _generate(loaded, [items[i] for i in idx], n, num_return_sequences=k, do_sample=True,
                          temperature=temperature, top_p=top_p, top_k=0)
        out += [[prefix + t for t in texts[j * k:(j + 1) * k]] for j in range(len(idx))]
    return out


def reference_greedy(loaded, items, n, *, batch_size):
    return [t for _, idx in batches(len(items), batch_size)
            for t in _generate(loaded, [items[i] for i in idx], n, do_sample=False, temperature=None, top_p=None,
                               top_k=None)]


@pytest.fixture
def qwen64():
    loaded, items = loaded_and_items("qwen25vl", "float64")
    yield loaded, items
    loaded_and_items("qwen25vl", "float32")


@pytest.mark.parametrize("batch_size,temperature,top_p", [(1, 1.0, 1.0), (2, 0.7, 0.9)])
def test_same_samples_as_generate_float64(qwen64, batch_size, temperature, top_p):
    from llavida_core.modelio import generation as fast

    loaded, items = qwen64
    args = (loaded, items, 4, temperature, 10, 3)
    want = reference_samples(*args, batch_size=batch_size, top_p=top_p, prefix="P:")
    got = fast.sample_answers(*args, batch_size=batch_size, top_p=top_p, prefix="P:")
    assert got == want
    assert len(got) == 2 and all(len(s) == 4 for s in got)
    assert len({t for s in got for t in s}) > 1  # really sampled, not one repeated answer
    other_seed = fast.sample_answers(loaded, items, 4, temperature, 10, 4, batch_size=batch_size, top_p=top_p,
                                     prefix="P:")
    assert other_seed != got


def test_greedy_answers_are_generates(qwen64):
    """What eval and SFT checkpoint selection decode (with the prefix cache, as they run) is generate's greedy."""
    from llavida_core.modelio import generation as fast

    loaded, items = qwen64
    want = reference_greedy(loaded, items, 8, batch_size=2)
    assert fast.greedy_answers(loaded, items, 8, batch_size=2) == want
    assert fast.greedy_answers(loaded, items, 8, batch_size=2, prefix_cache=False) == want


def test_shards_of_the_batches_merge_into_the_one_process_samples(qwen64):
    """pairs sampling over N processes: each takes every N-th batch (with its one-process seed)."""
    from llavida_core.modelio import generation as fast

    loaded, items = qwen64
    whole = fast.sample_answers(loaded, items, 3, 1.0, 8, 5, batch_size=1)
    parts = [fast.sample_answers(loaded, items, 3, 1.0, 8, 5, batch_size=1, shard=(r, 2)) for r in (0, 1)]
    assert parts[0][1] is None and parts[1][0] is None
    assert [parts[0][0], parts[1][1]] == whole
    greedy = [fast.greedy_answers(loaded, items, 8, batch_size=1, shard=(r, 2)) for r in (0, 1)]
    assert [greedy[0][0], greedy[1][1]] == fast.greedy_answers(loaded, items, 8, batch_size=1)


def test_a_lora_wrapped_qwen_keeps_its_3d_positions(tmp_path):
    """GRPO / TPO with LoRA decode through a peft wrapper: the mrope positions must still be the model's own
    (they silently fell back to 1-D before), so a zero-initialised adapter answers exactly as the bare model."""
    from peft import LoraConfig, get_peft_model

    from llavida_core.modelio import generation as fast
    from llavida_core.plugins import load_registry

    qwen = load_registry().backbone("qwen25vl")
    bare = qwen.preset("test")
    wrapped = qwen.preset("test")
    wrapped.model = get_peft_model(wrapped.model, LoraConfig(r=4, target_modules=["q_proj", "v_proj"]))
    items = loaded_and_items("qwen25vl")[1]
    scheme = wrapped.positions()
    assert scheme.rope_index.__func__ is type(bare.model.model).get_rope_index  # the model's own, unwrapped
    batch = model_inputs(wrapped.collate(items, padding_side="left"))
    ids, mask = batch["input_ids"], batch["attention_mask"]
    pos, _ = scheme.prompt(ids, mask, batch)
    assert pos.shape[0] == 3 and torch.equal(pos, bare.positions().prompt(ids, mask, batch)[0])
    assert not torch.equal(pos[0], (mask.cumsum(-1) - 1).clamp(min=0))  # not the 1-D fallback
    want = fast.greedy_answers(bare, items, 8, batch_size=2)
    assert fast.greedy_answers(wrapped, items, 8, batch_size=2) == want
