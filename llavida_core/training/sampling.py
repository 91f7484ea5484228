"""Encoded prompts for generation (the generation prompt at the end, optionally a prefilled answer start).

Every stage generates through the one engine (:mod:`llavida_core.inference.sampling` over
:mod:`llavida_core.inference.engine`): eval, SFT checkpoint selection, TPO pairs, GRPO roll-outs, ``predict``
and the latency benchmarks.
"""

from __future__ import annotations

from llavida_core.answer import DIRECT_TRIGGER
from llavida_core.inference.sampling import progress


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


def encode_prompts(loaded, samples: list, *, direct_prefill: bool = False) -> tuple[list, str]:
    """Encoded prompts (generation prompt at the end), optionally prefilled with the direct trigger."""
    from llavida_core.training.data import encode_sample

    prefix = DIRECT_TRIGGER if direct_prefill else ""
    encoded = []
    for s in progress(samples, desc="encoding prompts", unit="sample"):
        enc = encode_sample(loaded, s, with_answer=False)
        encoded.append(with_prefix(enc, loaded.tokenizer, prefix) if prefix else enc)
    return encoded, prefix
