"""Encoding a conversation + images into model inputs with per-token span ids, and batching.

The scheme (one source of truth for spans, docs/data-format.md "Loss spans"):

1. Render the prompt messages with the model's chat template and ``add_generation_prompt=True``; run
   the processor on that text and the images. The processor expands each image placeholder into the
   image's vision tokens, so every prompt position (text or image) has span id ``SPAN_PROMPT``.
2. Tokenise the answer text alone (``add_special_tokens=False``, with offsets) and give each token the
   span of its first non-space character (:func:`llavida_core.answer.token_span_ids`).
3. Append the template's end-of-turn text (whatever the template writes after the assistant content,
   e.g. ``<|im_end|>\\n``) as ``SPAN_OTHER`` so the model learns to stop.
4. ``labels`` = ids with prompt positions set to -100.

Because the image tokens are all in the prompt part and the answer is tokenised on its own, the span
ids cannot drift through image-token expansion. ``check_prefix_stable`` verifies that the concatenation
equals the tokenisation of the whole rendered conversation (a test runs it for every backbone).
"""

from __future__ import annotations

from typing import Any

from llavida_core.answer import SPAN_OTHER, SPAN_PROMPT, token_span_ids
from llavida_core.backbone import Encoded

# Keys padded along the sequence (with this fill; None: the pad token); every other tensor is concatenated
# along dim 0 (pixels, grids).
SEQUENCE_KEYS = {"input_ids": None, "attention_mask": 0, "labels": -100, "span_ids": SPAN_PROMPT,
                 "mm_token_type_ids": 0, "token_type_ids": 0}
# llavida's own batch fields: never passed to the model.
LLAVIDA_KEYS = ("span_ids", "loss_weights", "ref_logps")
ANSWER_SENTINEL = "\x00LLAVIDA_ANSWER\x00"


def count_images(messages: list[dict]) -> int:
    return sum(1 for m in messages if isinstance(m.get("content"), list)
               for c in m["content"] if isinstance(c, dict) and c.get("type") == "image")


def strip_image_fields(messages: list[dict]) -> list[dict]:
    """Messages as HF chat templates expect them (drop llavida's per-image ``view`` field)."""
    out = []
    for m in messages:
        content = m.get("content")
        if isinstance(content, list):
            content = [{"type": "image"} if isinstance(c, dict) and c.get("type") == "image" else c for c in content]
        out.append({"role": m["role"], "content": content})
    return out


def assistant(text: str) -> dict:
    return {"role": "assistant", "content": [{"type": "text", "text": text}]}


def render(processor, messages: list[dict], *, add_generation_prompt: bool) -> str:
    """``processor.apply_chat_template(..., tokenize=False)``, byte for byte, in a sandbox with a work budget (a
    checkpoint's template is code from elsewhere: :mod:`llavida_core.chat_render`)."""
    from llavida_core.chat_render import render_messages

    return render_messages(processor, strip_image_fields(messages), add_generation_prompt=add_generation_prompt)


def end_of_turn_text(processor, messages: list[dict]) -> str:
    """What the chat template writes after an assistant message's content (e.g. ``<|im_end|>\\n``)."""
    full = render(processor, list(messages) + [assistant(ANSWER_SENTINEL)], add_generation_prompt=False)
    return full[full.index(ANSWER_SENTINEL) + len(ANSWER_SENTINEL):]


def split_conversation(messages: list[dict], answer: str | None) -> tuple[list[dict], str | None]:
    """A trailing assistant message is the answer (when ``answer`` is not given separately)."""
    if messages and messages[-1].get("role") == "assistant":
        if answer is not None:
            raise ValueError("pass the answer either as the last assistant message or as `answer`, not both")
        content = messages[-1]["content"]
        text = content if isinstance(content, str) else "".join(
            c.get("text", "") for c in content if isinstance(c, dict) and c.get("type") == "text")
        return list(messages[:-1]), text
    return list(messages), answer


def encode_conversation(processor, messages: list[dict], images: list, answer: str | None = None, *,
                        image_token: str, processor_kwargs: dict | None = None) -> Encoded:
    """Encode ``messages`` (+ optional ``answer``) and ``images`` through a HF processor.

    ``image_token``: the placeholder the chat template writes per image (counted against ``images``).
    """
    import torch

    messages, answer = split_conversation(messages, answer)
    images = list(images or [])
    n_items = count_images(messages)
    prompt_text = render(processor, messages, add_generation_prompt=True)
    n_placeholders = prompt_text.count(image_token)
    if n_items != len(images) or n_placeholders != len(images):
        raise ValueError(f"image count mismatch: the conversation has {n_items} image item(s) "
                         f"({n_placeholders} {image_token} placeholder(s) after rendering) but "
                         f"{len(images)} image(s) were given")
    prompt = processor(text=[prompt_text], images=images or None, return_tensors="pt", **(processor_kwargs or {}))
    inputs = {k: v for k, v in prompt.items()}
    prompt_len = int(inputs["input_ids"].shape[1])
    meta: dict[str, Any] = {"num_images": len(images), "prompt_text": prompt_text}
    if answer is None:
        span_ids = torch.full((1, prompt_len), SPAN_PROMPT, dtype=torch.long)
        return Encoded(inputs=inputs, span_ids=span_ids, labels=None, prompt_length=prompt_len, meta=meta)

    tokenizer = getattr(processor, "tokenizer", processor)
    ans = tokenizer(answer, add_special_tokens=False, return_offsets_mapping=True)
    ans_ids = list(ans["input_ids"])
    ans_spans = [int(s) for s in token_span_ids(answer, ans["offset_mapping"])]
    eot = end_of_turn_text(processor, messages)
    eot_ids = list(tokenizer(eot, add_special_tokens=False)["input_ids"]) if eot else []
    tail = torch.tensor([ans_ids + eot_ids], dtype=torch.long)
    tail_spans = torch.tensor([ans_spans + [SPAN_OTHER] * len(eot_ids)], dtype=torch.long)

    input_ids = torch.cat([inputs["input_ids"], tail], dim=1)
    inputs["input_ids"] = input_ids
    for key in ("attention_mask",):
        if key in inputs:
            inputs[key] = torch.cat([inputs[key], torch.ones_like(tail)], dim=1)
    for key in ("mm_token_type_ids", "token_type_ids"):
        if key in inputs:
            inputs[key] = torch.cat([inputs[key], torch.zeros_like(tail)], dim=1)
    span_ids = torch.cat([torch.full((1, prompt_len), SPAN_PROMPT, dtype=torch.long), tail_spans], dim=1)
    labels = input_ids.clone()
    labels[:, :prompt_len] = -100
    meta.update(answer=answer, end_of_turn=eot)
    return Encoded(inputs=inputs, span_ids=span_ids, labels=labels, prompt_length=prompt_len, meta=meta)


def check_prefix_stable(processor, messages: list[dict], images: list, answer: str, encoded: Encoded, *,
                        processor_kwargs: dict | None = None) -> None:
    """Raise AssertionError unless ``encoded`` equals the processor's encoding of the whole conversation."""
    messages, _ = split_conversation(messages, None)
    prompt_text = render(processor, messages, add_generation_prompt=True)
    full_text = render(processor, messages + [assistant(answer)], add_generation_prompt=False)
    assert full_text.startswith(prompt_text), "chat template: generation prompt is not a prefix of prompt + answer"
    assert full_text[len(prompt_text):].startswith(answer), "chat template rewrites the answer text"
    full = processor(text=[full_text], images=images or None, return_tensors="pt", **(processor_kwargs or {}))
    got, want = encoded.inputs["input_ids"][0].tolist(), full["input_ids"][0].tolist()
    assert got == want, f"concatenated encoding differs from the full conversation's at token " \
        f"{next((i for i, (a, b) in enumerate(zip(got, want)) if a != b), min(len(got), len(want)))}"


def collate(items: list[Encoded], *, pad_token_id: int, padding_side: str = "right") -> dict[str, Any]:
    """Pad sequence tensors (ids, mask, labels, span ids) and concatenate the rest (pixels, grids)."""
    import torch

    if padding_side not in ("left", "right"):
        raise ValueError(f"padding_side must be 'left' or 'right', not {padding_side!r}")
    if not items:
        raise ValueError("collate needs at least one encoded sample")
    rows = []
    for item in items:
        row = dict(item.inputs)
        if item.labels is not None:
            row["labels"] = item.labels
        if item.span_ids is not None:
            row["span_ids"] = item.span_ids
        rows.append(row)
    keys = [k for k in rows[0]]
    for row in rows[1:]:
        if set(row) != set(keys):
            raise ValueError(f"cannot batch samples with different fields: {sorted(keys)} vs {sorted(row)}")
    width = max(int(r["input_ids"].shape[1]) for r in rows)
    batch: dict[str, Any] = {}
    for key in keys:
        values = [r[key] for r in rows]
        if key in SEQUENCE_KEYS:
            fill = pad_token_id if key == "input_ids" else SEQUENCE_KEYS[key]
            padded = []
            for v in values:
                pad = torch.full((1, width - v.shape[1]), fill, dtype=v.dtype)
                padded.append(torch.cat([v, pad] if padding_side == "right" else [pad, v], dim=1))
            batch[key] = torch.cat(padded, dim=0)
        elif all(hasattr(v, "shape") for v in values):
            batch[key] = torch.cat(values, dim=0)
        else:
            batch[key] = [x for v in values for x in (v if isinstance(v, list) else [v])]
    return batch


def model_inputs(batch: dict[str, Any], *, labels: bool = False) -> dict[str, Any]:
    """The batch without llavida's own fields (:data:`LLAVIDA_KEYS`), ready for ``model(**inputs)`` or
    ``generate``; ``labels=True`` keeps ``labels`` (the model then computes its own loss)."""
    drop = LLAVIDA_KEYS if labels else (*LLAVIDA_KEYS, "labels")
    return {k: v for k, v in batch.items() if k not in drop}
