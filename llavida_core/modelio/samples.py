"""NuScenes-TP records -> samples -> encoded prompts (:class:`~llavida_core.backbone.Encoded`), for training and
inference alike.

A record's ``conversations`` is ``[user message, assistant message]`` in the generic message format
(image items carry ``"view"``); the prompt is everything before the last assistant message. An encoded prompt
ends with the generation prompt, optionally followed by a prefilled answer start (:func:`with_prefix`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from llavida_core.answer import DIRECT_TRIGGER
from llavida_core.errors import UserError


@dataclass
class Sample:
    token: str
    messages: list[dict]  # the prompt (no assistant turn); image items keep their "view"
    image_paths: list[str]
    answer: str | None
    record: dict = field(repr=False, default_factory=dict)

    @property
    def gt_traj(self) -> np.ndarray:
        return np.asarray(self.record["ego_future"], dtype=np.float64)

    @property
    def gt_mask(self) -> np.ndarray:
        return np.asarray(self.record["ego_future_mask"], dtype=np.float64)

    @property
    def complete_gt(self) -> bool:
        return bool(np.all(self.gt_mask > 0))

    def target(self, occupancy: dict | None = None, sample_map=None):
        """What a reward scores an answer of this sample against (:class:`llavida_core.reward.Target`)."""
        from llavida_core.reward import Target

        return Target(self.gt_traj, self.gt_mask, self.record, dict(occupancy or {}), sample_map)


def message_text(message: dict) -> str:
    content = message.get("content")
    if isinstance(content, str):
        return content
    return "".join(c.get("text", "") for c in content if isinstance(c, dict) and c.get("type") == "text")


def image_views(messages: list[dict]) -> list[str]:
    return [c.get("view") for m in messages if isinstance(m.get("content"), list)
            for c in m["content"] if isinstance(c, dict) and c.get("type") == "image"]


def sample_from_record(record: dict, image_path: Callable[[dict, str], Any]) -> Sample:
    conv = record.get("conversations")
    token = record.get("sample_token", "?")
    if not isinstance(conv, list) or not conv:
        raise UserError(f"record {token}: no conversations")
    if conv[-1].get("role") == "assistant":
        prompt, answer = conv[:-1], message_text(conv[-1])
    else:
        prompt, answer = conv, None
    views = image_views(prompt)
    if any(v is None for v in views):
        raise UserError(f"record {token}: an image item has no 'view'")
    return Sample(token=token, messages=prompt, image_paths=[str(image_path(record, v)) for v in views],
                  answer=answer, record=record)


def load_samples(dataset, split: str, limit: int | None = None) -> list[Sample]:
    """Samples of ``split`` in the dataset's record order (deterministic)."""
    records = list(dataset.records(split))
    if limit is not None:
        records = records[:limit]
    return [sample_from_record(r, dataset.image_path) for r in records]


def pick(rows: list, limit: int | None, subset: str = "first") -> list:
    """``limit`` of ``rows``: the first N (``subset="first"``) or N spread evenly over them (``"spread"``: every
    scene, not the first few, when records go scene by scene; the eval stage's ``eval.subset``)."""
    if limit is None or limit >= len(rows):
        return rows
    if subset == "spread":
        return [rows[i * len(rows) // limit] for i in range(limit)]
    return rows[:limit]


def load_images(paths: list[str]) -> list:
    """RGB images; a missing, damaged, truncated or oversized file is one line naming it (llavida_core/images.py)."""
    from llavida_core.images import load_rgb

    return [load_rgb(p) for p in paths]


def encode_sample(loaded, sample: Sample, answer: str | None = None, *, with_answer: bool = True):
    """Encode a sample's prompt (+ its own answer, or ``answer``) with the backbone."""
    text = answer if answer is not None else (sample.answer if with_answer else None)
    return loaded.encode(sample.messages, load_images(sample.image_paths), answer=text)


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
    from llavida_core.modelio.generation import progress

    prefix = DIRECT_TRIGGER if direct_prefill else ""
    encoded = []
    for s in progress(samples, desc="encoding prompts", unit="sample"):
        enc = encode_sample(loaded, s, with_answer=False)
        encoded.append(with_prefix(enc, loaded.tokenizer, prefix) if prefix else enc)
    return encoded, prefix
