"""Generation for TPO sampling (K answers per prompt) and for greedy prediction.

:func:`sample_answers` is the one entry point TPO uses, so a faster sampler (issue 7's shared-prefix
KV cache, vLLM) can replace it without touching pair construction. Both functions batch prompts with left
padding and are deterministic for a seed and batch size: the RNG is re-seeded per batch from
``(seed, batch index)``.
"""

from __future__ import annotations

from llavida_core.answer import DIRECT_TRIGGER
from llavida_core.inference.sampling import _batches, _tqdm


def _pad_token_id(loaded) -> int:
    tok = loaded.tokenizer
    return tok.pad_token_id if tok.pad_token_id is not None else tok.eos_token_id


def _stop_token_ids(loaded) -> list[int] | None:
    """End-of-turn ids: the tokenizer's eos plus the first token of the template's end-of-turn text."""
    ids = []
    tok = loaded.tokenizer
    if tok.eos_token_id is not None:
        ids.append(int(tok.eos_token_id))
    gen = getattr(loaded.model, "generation_config", None)
    eos = getattr(gen, "eos_token_id", None)
    for e in (eos if isinstance(eos, list) else [eos]):
        if e is not None and int(e) not in ids:
            ids.append(int(e))
    return ids or None


def with_prefix(encoded, tokenizer, prefix: str):
    """The encoded prompt with ``prefix`` appended to the assistant turn (e.g. the direct-output trigger)."""
    import copy

    import torch

    ids = tokenizer(prefix, add_special_tokens=False)["input_ids"]
    out = copy.copy(encoded)
    inputs = dict(encoded.inputs)
    extra = torch.tensor([ids], dtype=inputs["input_ids"].dtype)
    inputs["input_ids"] = torch.cat([inputs["input_ids"], extra], dim=1)
    if "attention_mask" in inputs:
        inputs["attention_mask"] = torch.cat([inputs["attention_mask"], torch.ones_like(extra)], dim=1)
    for key in ("mm_token_type_ids", "token_type_ids"):
        if key in inputs:
            inputs[key] = torch.cat([inputs[key], torch.zeros_like(extra)], dim=1)
    out.inputs = inputs
    if encoded.span_ids is not None:
        out.span_ids = torch.cat([encoded.span_ids, torch.zeros_like(extra)], dim=1)
    out.prompt_length = int(inputs["input_ids"].shape[1])
    return out


def _generate(loaded, encoded: list, *, max_new_tokens: int, num_return_sequences: int = 1, do_sample: bool,
              temperature: float = 1.0, top_p: float = 1.0) -> list[str]:
    import torch

    from llavida_core.backbones.encoding import model_inputs

    batch = model_inputs(loaded.collate(list(encoded), padding_side="left"))
    kwargs = {"max_new_tokens": max_new_tokens, "pad_token_id": _pad_token_id(loaded),
              "eos_token_id": _stop_token_ids(loaded), "num_return_sequences": num_return_sequences}
    if do_sample:
        kwargs.update(do_sample=True, temperature=temperature, top_p=top_p, top_k=0)
    else:
        kwargs.update(do_sample=False, temperature=None, top_p=None, top_k=None)
    model = loaded.model
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            device = next(model.parameters()).device
            batch = {k: (v.to(device) if hasattr(v, "to") else v) for k, v in batch.items()}
            out = model.generate(**batch, **kwargs)
    finally:
        model.train(was_training)
    new = out[:, batch["input_ids"].shape[1]:].cpu()
    return loaded.tokenizer.batch_decode(new, skip_special_tokens=True)


def sample_answers(loaded, encoded_prompts: list, k: int, temperature: float, max_new_tokens: int, seed: int,
                   *, batch_size: int = 1, top_p: float = 1.0, prefix: str = "",
                   desc: str = "sampling") -> list[list[str]]:
    """``k`` sampled answers per encoded prompt (a list of ``k`` strings each, prefix included)."""
    import torch

    out: list[list[str]] = []
    for b, idx in _tqdm(list(_batches(len(encoded_prompts), batch_size)), desc=desc, unit="batch"):
        torch.manual_seed(seed * 1_000_003 + b)
        texts = _generate(loaded, [encoded_prompts[i] for i in idx], max_new_tokens=max_new_tokens,
                          num_return_sequences=k, do_sample=True, temperature=temperature, top_p=top_p)
        for j in range(len(idx)):
            out.append([prefix + t for t in texts[j * k:(j + 1) * k]])
    return out


def greedy_answers(loaded, encoded_prompts: list, max_new_tokens: int, *, batch_size: int = 8,
                   prefix: str = "", desc: str = "predicting") -> list[str]:
    """One greedy answer per encoded prompt (prefix included)."""
    out: list[str] = []
    for _, idx in _tqdm(list(_batches(len(encoded_prompts), batch_size)), desc=desc, unit="batch"):
        texts = _generate(loaded, [encoded_prompts[i] for i in idx], max_new_tokens=max_new_tokens,
                          do_sample=False)
        out.extend(prefix + t for t in texts)
    return out


def encode_prompts(loaded, samples: list, *, direct_prefill: bool = False) -> tuple[list, str]:
    """Encoded prompts (generation prompt at the end), optionally prefilled with the direct trigger."""
    from llavida_core.training.data import encode_sample

    prefix = DIRECT_TRIGGER if direct_prefill else ""
    encoded = []
    for s in _tqdm(samples, desc="encoding prompts", unit="sample"):
        enc = encode_sample(loaded, s, with_answer=False)
        encoded.append(with_prefix(enc, loaded.tokenizer, prefix) if prefix else enc)
    return encoded, prefix
