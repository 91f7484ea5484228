"""Batched answers through the one engine: sampled (TPO pairs, GRPO roll-outs) and greedy (eval, SFT checkpoint
selection, TPO's greedy y-).

``generate(num_return_sequences=K)`` repeats every prompt K times before the prefill, so the vision tower
and the whole prompt run K times. :func:`sample_answers` seeds as that would (``seed * 1_000_003 + batch
index`` per batch) but runs the prompt once and copies its cache to K rows; the K continuations then decode
together exactly as in ``generate`` (one ``multinomial`` call over all rows per step), so in float64 with the
same seed it returns the same samples. In float32 the prefill's rounding differs by ~1e-7 from
``generate``'s, which can flip a rare near-tie token: the same distribution, not bit-identical samples.
"""

from __future__ import annotations

from collections.abc import Iterable

from llavida_core.modelio.engine import PrefixCache, decode_texts, generate


def progress(iterable, **kwargs):
    """A terminal's bar of a step inside a stage (encoding, sampling, greedy answers), gone when done: the train
    log keeps one bar per stage."""
    from tqdm.auto import tqdm

    return tqdm(iterable, disable=None, leave=False, **kwargs)


def batches(n: int, size: int) -> Iterable[tuple[int, range]]:
    for b, start in enumerate(range(0, n, size)):
        yield b, range(start, min(n, start + size))


def _prefix_cache(loaded, prefix_cache):
    if prefix_cache is True:
        return PrefixCache(loaded)
    return prefix_cache or None


def _my_batches(n: int, size: int, shard: tuple[int, int]) -> list[tuple[int, range]]:
    """The batches of ``shard = (rank, world)``: every world-th one, so the batches (and their seeds) are
    the one-process batches whatever the number of processes."""
    rank, world = shard
    return [(b, idx) for b, idx in batches(n, size) if b % world == rank]


def sample_answers(loaded, encoded_prompts: list, k: int, temperature: float, max_new_tokens: int, seed: int,
                   *, batch_size: int = 1, top_p: float = 1.0, prefix: str = "", desc: str = "sampling",
                   prefix_cache: PrefixCache | bool = True, shard: tuple[int, int] = (0, 1)) -> list:
    """``k`` sampled answers per encoded prompt (a list of ``k`` strings each, ``prefix`` included).

    Seeding as the naive sampler: ``torch.manual_seed(seed * 1_000_003 + batch index)`` per batch of
    ``batch_size`` prompts. ``prefix_cache``: also reuse the constant text prefix across prompts (a
    :class:`PrefixCache`, ``True`` for a fresh one, ``False`` for none). ``shard = (rank, world)``: only this
    process's batches; the other prompts get ``None`` (the training pipeline's ``gather_merge`` merges them).
    """
    import torch

    cache = _prefix_cache(loaded, prefix_cache)
    out: list = [None] * len(encoded_prompts)
    for b, idx in progress(_my_batches(len(encoded_prompts), batch_size, shard), desc=desc, unit="batch"):
        torch.manual_seed(seed * 1_000_003 + b)
        gen = generate(loaded, [encoded_prompts[i] for i in idx], max_new_tokens=max_new_tokens, do_sample=True,
                       temperature=temperature, top_p=top_p, expand=k, prefix_cache=cache)
        texts = decode_texts(loaded, gen.tokens)
        for j, i in enumerate(idx):
            out[i] = [prefix + t for t in texts[j * k:(j + 1) * k]]
    return out


def greedy_answers(loaded, encoded_prompts: list, max_new_tokens: int, *, batch_size: int = 8, prefix: str = "",
                   desc: str = "predicting", prefix_cache: PrefixCache | bool = True,
                   shard: tuple[int, int] = (0, 1)) -> list:
    """One greedy answer per encoded prompt (``prefix`` included). ``shard`` as in :func:`sample_answers`."""
    cache = _prefix_cache(loaded, prefix_cache)
    out: list = [None] * len(encoded_prompts)
    for _, idx in progress(_my_batches(len(encoded_prompts), batch_size, shard), desc=desc, unit="batch"):
        gen = generate(loaded, [encoded_prompts[i] for i in idx], max_new_tokens=max_new_tokens, prefix_cache=cache)
        for i, text in zip(idx, decode_texts(loaded, gen.tokens)):
            out[i] = prefix + text
    return out
