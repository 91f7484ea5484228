"""Prefill + token-by-token decoding with a reusable prefix KV cache (paper §4.4 (iii)).

Why a loop of our own instead of ``generate``: we need the prefill / roll-out split for timing, a KV cache
that starts from a constant prefix computed once, and a prompt cache expanded K ways for sampling. The loop
reproduces ``generate``'s arithmetic (float32 logits, the same logits warpers, one ``multinomial`` call per
step over all rows, pad after a row has stopped), so in float64 it yields the same tokens.

Layout of a batch. The cached prefix is shared, so padding goes *between* prefix and suffix::

    [ prefix (P, cached) | pad ... pad | suffix_i ]   attention mask  [1]*P + [0]*pad_i + [1]*len(suffix_i)

Positions are computed over that whole row with its mask (pads skipped), exactly as ``generate`` computes
them for a left-padded row, so each row sees the positions it would see alone:

* 1-D rope (LLaMA-3, Qwen3 in InternVL): ``cumsum(mask) - 1`` (:class:`llavida_core.backbone.Positions`, the
  default);
* Qwen2.5-VL's 3-D mrope: the model's own public ``get_rope_index`` over the whole row (prefix + images);
  decode tokens continue at ``text index + rope delta`` on all three axes, as in ``generate``. The backbone
  supplies it (``LoadedBackbone.positions()``, :mod:`llavida_core.backbones.positions`): nothing here knows a
  model family.

The prefix is the text before the first image token (chat-template start, system prompt, and with the
``schema_first`` layout the whole constant instruction), so the vision tower only ever runs on the suffix.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from llavida_core.backbones.encoding import LLAVIDA_KEYS, SEQUENCE_KEYS, model_inputs

# Model inputs along the sequence (sliced past a cached prefix): the padded sequence keys that reach the model.
SLICED_KEYS = tuple(k for k in SEQUENCE_KEYS if k not in (*LLAVIDA_KEYS, "labels"))


# ---------------------------------------------------------------- small helpers
def model_device(model):
    return next(model.parameters()).device


def synchronize(device) -> None:
    """Wait for queued GPU work so ``perf_counter`` measures it (no-op on the CPU)."""
    import torch

    if getattr(device, "type", "cpu") == "cuda":
        torch.cuda.synchronize(device)


def pad_token_id(loaded) -> int:
    tok = loaded.tokenizer
    return int(tok.pad_token_id if tok.pad_token_id is not None else tok.eos_token_id)


def stop_token_ids(loaded) -> list[int]:
    """The tokenizer's eos plus the model's ``generation_config.eos_token_id`` (as TPO sampling uses)."""
    ids: list[int] = []
    tok = loaded.tokenizer
    if tok.eos_token_id is not None:
        ids.append(int(tok.eos_token_id))
    eos = getattr(getattr(loaded.model, "generation_config", None), "eos_token_id", None)
    for e in (eos if isinstance(eos, list) else [eos]):
        if e is not None and int(e) not in ids:
            ids.append(int(e))
    return ids


def image_token_id(loaded) -> int | None:
    """The id of the token an image's features replace (config first, else the backbone's placeholder)."""
    config = loaded.model.config
    for name in ("image_token_id", "image_token_index"):
        value = getattr(config, name, None)
        if isinstance(value, int):
            return value
    token = loaded.image_token
    if token is None:
        return None
    tid = loaded.tokenizer.convert_tokens_to_ids(token)
    return int(tid) if isinstance(tid, int) and tid >= 0 else None


def text_prefix_length(ids, image_id: int | None) -> int:
    """Tokens before the first image token (at most all but one: the last prompt token is always run)."""
    n = int(ids.shape[0])
    if image_id is not None:
        hits = (ids == image_id).nonzero()
        if len(hits):
            return min(int(hits[0, 0]), n - 1)
    return n - 1


def common_prefix_length(rows: list, limit: int) -> int:
    """Length of the longest common prefix of 1-D id tensors, at most ``limit``."""
    first = rows[0][:limit]
    n = int(first.shape[0])
    for r in rows[1:]:
        m = min(n, int(r.shape[0]))
        diff = (r[:m] != first[:m]).nonzero()
        n = int(diff[0, 0]) if len(diff) else m
    return n


# ---------------------------------------------------------------- the prefix cache
class PrefixCache:
    """Key/value states of constant prompt prefixes, computed once and reused for every sample.

    Keyed by the prefix token ids and the model's dtype/device (a few entries, least recently used
    evicted). The stored tensors are never written to: a cache layer grows by concatenation, so each request
    gets fresh layers around them. The states belong to the current weights: call :meth:`clear` after
    changing them (a training step).
    """

    def __init__(self, loaded, max_entries: int = 4):
        self.loaded = loaded
        self.max_entries = max_entries
        self._entries: OrderedDict[tuple, list] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def clear(self) -> None:
        self._entries.clear()

    def _compute(self, prefix_ids) -> list:
        import torch
        from transformers import DynamicCache

        model = self.loaded.model
        device = model_device(model)
        ids = prefix_ids.reshape(1, -1).to(device)
        cache = DynamicCache(config=model.config)
        # text before any image: plain positions 0..P-1 on every rope axis
        pos = torch.arange(ids.shape[1], device=device).reshape(1, -1)
        was_training = model.training
        model.eval()
        try:
            with torch.inference_mode():
                model(input_ids=ids, attention_mask=torch.ones_like(ids), position_ids=pos, cache=cache,
                      use_cache=True, logits_to_keep=1)
        finally:
            model.train(was_training)
        return [(k, v) for k, v, *_ in cache]

    def states(self, prefix_ids) -> list:
        p = next(self.loaded.model.parameters())
        key = (str(p.dtype), str(p.device), *(int(t) for t in prefix_ids.tolist()))
        if key in self._entries:
            self.hits += 1
            self._entries.move_to_end(key)
            return self._entries[key]
        self.misses += 1
        states = self._compute(prefix_ids)
        self._entries[key] = states
        while len(self._entries) > self.max_entries:
            self._entries.popitem(last=False)
        return states

    def warm(self, prefix_ids) -> None:
        """Compute (or touch) the entry for ``prefix_ids`` ahead of time (done once, before a run)."""
        self.states(prefix_ids)

    def cache_for(self, prefix_ids, batch_size: int):
        """A fresh ``DynamicCache`` holding the prefix, ``batch_size`` rows."""
        from transformers import DynamicCache

        states = self.states(prefix_ids)
        data = [(k.expand(batch_size, *k.shape[1:]), v.expand(batch_size, *v.shape[1:])) for k, v in states]
        return DynamicCache(ddp_cache_data=data, config=self.loaded.model.config)


# ---------------------------------------------------------------- prefill / decode
@dataclass
class DecodeState:
    cache: Any
    logits: Any  # (B, V) float32, the next-token logits
    mask: Any  # (B, L) attention mask over cache + current tokens
    text_index: Any  # (B,) text position of the next token (valid tokens so far)
    delta: Any  # (B, 1) rope delta
    ids: Any  # (B, L) prompt ids as the model saw them (for warpers that read the context)
    prompt_tokens: list[int] = field(default_factory=list)
    prefix_tokens: int = 0
    positions: Any = None  # the backbone's Positions (its ``step`` places each decoded token)


def _slice_sequence(inputs: dict, start: int) -> dict:
    return {k: (v[:, start:] if k in SLICED_KEYS else v) for k, v in inputs.items()}


def _to(batch: dict, device) -> dict:
    return {k: (v.to(device) if hasattr(v, "to") else v) for k, v in batch.items()}


def prefill(loaded, items: list, *, prefix_cache: PrefixCache | None = None, expand: int = 1) -> DecodeState:
    """Run the prompts of ``items`` (Encoded, one batch) once; ``expand`` repeats every row that many times
    (``repeat_interleave``, the order ``generate(num_return_sequences=K)`` uses)."""
    import torch
    from transformers import DynamicCache

    from llavida_core.backbone import Encoded

    model = loaded.model
    device = model_device(model)
    rows = [it.inputs["input_ids"][0] for it in items]
    p = 0
    if prefix_cache is not None:
        image_id = image_token_id(loaded)
        limit = min(text_prefix_length(r, image_id) for r in rows)
        p = common_prefix_length(rows, limit)
    suffix = [Encoded(inputs=_slice_sequence(model_inputs(it.inputs), p)) for it in items]
    batch = model_inputs(loaded.collate(suffix, padding_side="left"))
    batch = _to(batch, device)
    b = len(items)
    prefix_ids = rows[0][:p].to(device)
    full_ids = torch.cat([prefix_ids.reshape(1, -1).expand(b, p), batch["input_ids"]], dim=1)
    full_mask = torch.cat([torch.ones(b, p, dtype=batch["attention_mask"].dtype, device=device),
                           batch["attention_mask"]], dim=1)
    scheme = loaded.positions()
    positions, delta = scheme.prompt(full_ids, full_mask, batch)
    cache = prefix_cache.cache_for(prefix_ids, b) if p else DynamicCache(config=model.config)
    kwargs = {k: v for k, v in batch.items() if k not in ("input_ids", "attention_mask")}
    out = model(input_ids=batch["input_ids"], attention_mask=full_mask, position_ids=positions[..., p:],
                cache=cache, use_cache=True, logits_to_keep=1, **kwargs)
    # float32 next-token logits, as generate() takes them
    logits = out.logits[:, -1].to(copy=True, dtype=torch.float32)
    text_index = full_mask.long().sum(-1)
    prompt_tokens = [int(n) for n in text_index.tolist()]
    if expand > 1:
        cache.batch_repeat_interleave(expand)
        logits, full_mask, text_index, delta, full_ids = (t.repeat_interleave(expand, dim=0) for t in
                                                          (logits, full_mask, text_index, delta, full_ids))
        prompt_tokens = [n for n in prompt_tokens for _ in range(expand)]
    return DecodeState(cache=cache, logits=logits, mask=full_mask, text_index=text_index, delta=delta,
                       ids=full_ids, prompt_tokens=prompt_tokens, prefix_tokens=p, positions=scheme)


def logits_warpers(loaded, *, do_sample: bool, temperature: float = 1.0, top_p: float = 1.0):
    """The warpers ``generate`` would apply for these settings (repetition penalty from the model's
    generation config, then temperature and top-p when sampling), in ``generate``'s order."""
    from transformers import (
        LogitsProcessorList,
        RepetitionPenaltyLogitsProcessor,
        TemperatureLogitsWarper,
        TopPLogitsWarper,
    )

    procs = LogitsProcessorList()
    penalty = getattr(getattr(loaded.model, "generation_config", None), "repetition_penalty", None)
    if penalty is not None and penalty != 1.0:
        procs.append(RepetitionPenaltyLogitsProcessor(penalty=penalty))
    if do_sample:
        if temperature is not None and temperature != 1.0:
            procs.append(TemperatureLogitsWarper(temperature))
        if top_p is not None and top_p < 1.0:
            procs.append(TopPLogitsWarper(top_p=top_p, min_tokens_to_keep=1))
    return procs


@dataclass
class Generation:
    tokens: Any  # (B, T) new token ids, pad after a row stopped
    lengths: list[int]  # new tokens per row up to and including its stop token
    prefill_ms: float  # prompt forward + first token (time to first token)
    rollout_ms: float  # the remaining tokens
    prompt_tokens: list[int]
    prefix_tokens: int


def decode(loaded, state: DecodeState, *, max_new_tokens: int, min_new_tokens: int = 0, do_sample: bool = False,
           temperature: float = 1.0, top_p: float = 1.0, stop_ids: list[int] | None = None,
           on_first_token: Callable[[], None] | None = None):
    """Greedy or sampled continuation of ``state``; returns ``(tokens (B, T), lengths)``.

    ``min_new_tokens`` masks the stop tokens for that many steps (``generate``'s ``min_new_tokens``);
    ``min_new_tokens == max_new_tokens`` forces a fixed length (benchmarks of untrained models).
    """
    import torch

    model = loaded.model
    stop_ids = stop_token_ids(loaded) if stop_ids is None else list(stop_ids)
    pad = pad_token_id(loaded)
    procs = logits_warpers(loaded, do_sample=do_sample, temperature=temperature, top_p=top_p)
    device = state.logits.device
    stop = torch.tensor(stop_ids, dtype=torch.long, device=device)
    b = state.logits.shape[0]
    unfinished = torch.ones(b, dtype=torch.long, device=device)
    lengths = torch.zeros(b, dtype=torch.long, device=device)
    context = state.ids
    out = []
    logits = state.logits
    for step in range(max_new_tokens):
        if step < min_new_tokens and len(stop_ids):
            logits = logits.clone()
            logits[:, stop] = float("-inf")
        scores = procs(context, logits) if len(procs) else logits
        if do_sample:
            nxt = torch.multinomial(torch.softmax(scores, dim=-1), num_samples=1).squeeze(1)
        else:
            nxt = torch.argmax(scores, dim=-1)
        nxt = nxt * unfinished + pad * (1 - unfinished)
        lengths += unfinished
        out.append(nxt)
        if step == 0 and on_first_token is not None:
            on_first_token()
        if len(stop_ids):
            unfinished = unfinished & ~torch.isin(nxt, stop).long()
        if step == max_new_tokens - 1 or not bool(unfinished.any()):
            break
        context = torch.cat([context, nxt[:, None]], dim=1)
        state.mask = torch.cat([state.mask, torch.ones(b, 1, dtype=state.mask.dtype, device=device)], dim=1)
        res = model(input_ids=nxt[:, None], attention_mask=state.mask,
                    position_ids=state.positions.step(state.text_index, state.delta), cache=state.cache,
                    use_cache=True)
        state.text_index = state.text_index + 1
        logits = res.logits[:, -1].to(copy=True, dtype=torch.float32)
    tokens = torch.stack(out, dim=1) if out else torch.zeros(b, 0, dtype=torch.long, device=device)
    return tokens, [int(n) for n in lengths.tolist()]


def generate(loaded, items: list, *, max_new_tokens: int, min_new_tokens: int = 0, do_sample: bool = False,
             temperature: float = 1.0, top_p: float = 1.0, expand: int = 1,
             prefix_cache: PrefixCache | None = None, stop_ids: list[int] | None = None) -> Generation:
    """Prefill ``items`` as one batch (optionally from the prefix cache, optionally expanded K ways) and
    decode; times the prefill (to the first token) and the roll-out separately."""
    import torch

    model = loaded.model
    device = model_device(model)
    was_training = model.training
    model.eval()
    marks: list[float] = []

    def first_token():
        synchronize(device)
        marks.append(time.perf_counter())

    try:
        with torch.inference_mode():
            synchronize(device)
            t0 = time.perf_counter()
            state = prefill(loaded, items, prefix_cache=prefix_cache, expand=expand)
            tokens, lengths = decode(loaded, state, max_new_tokens=max_new_tokens, min_new_tokens=min_new_tokens,
                                     do_sample=do_sample, temperature=temperature, top_p=top_p,
                                     stop_ids=stop_ids, on_first_token=first_token)
            synchronize(device)
            t2 = time.perf_counter()
    finally:
        model.train(was_training)
    t1 = marks[0] if marks else t2
    return Generation(tokens=tokens.cpu(), lengths=lengths, prefill_ms=(t1 - t0) * 1e3, rollout_ms=(t2 - t1) * 1e3,
                      prompt_tokens=state.prompt_tokens, prefix_tokens=state.prefix_tokens)


def decode_texts(loaded, tokens) -> list[str]:
    return loaded.tokenizer.batch_decode(tokens, skip_special_tokens=True)
