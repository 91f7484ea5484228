"""NuScenes-TP records -> training samples -> :class:`~llavida_core.backbone.Encoded` items and batches.

A record's ``conversations`` is ``[user message, assistant message]`` in the generic message format
(image items carry ``"view"``); the prompt is everything before the last assistant message.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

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


def sequence_length(encoded) -> int:
    return int(encoded.inputs["input_ids"].shape[1])


class EncodedDataset:
    """A map-style dataset of encoded samples (``torch.utils.data.Dataset`` protocol).

    Encodes lazily; ``cache=True`` keeps each encoding after first use (small data, several epochs).
    """

    def __init__(self, items: list, encode: Callable[[Any], Any], *, cache: bool = True):
        self.items = list(items)
        self._encode = encode
        self._cache: dict[int, Any] | None = {} if cache else None

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int):
        if self._cache is not None and i in self._cache:
            return self._cache[i]
        out = self._encode(self.items[i])
        if self._cache is not None:
            self._cache[i] = out
        return out


class TokenCounter:
    """Counts non-pad tokens the collator hands to training (for tokens/s)."""

    def __init__(self):
        self.tokens = 0

    def add(self, batch: dict) -> None:
        mask = batch.get("attention_mask")
        self.tokens += int(mask.sum()) if mask is not None else int(batch["input_ids"].numel())


class SFTCollator:
    """Right-padded batch + per-token ``loss_weights`` from the span ids (λ on meta-action/trajectory)."""

    def __init__(self, loaded, lam: float, counter: TokenCounter | None = None):
        self.loaded, self.lam, self.counter = loaded, lam, counter

    def __call__(self, items: list) -> dict:
        from llavida_core.training.loss import span_weights

        batch = self.loaded.collate(items, padding_side="right")
        batch["loss_weights"] = span_weights(batch["span_ids"], batch["labels"], self.lam)
        if self.counter is not None:
            self.counter.add(batch)
        return batch


class PairCollator:
    """Chosen rows then rejected rows in one right-padded batch, plus ``ref_logps`` (B, 2)."""

    def __init__(self, loaded, counter: TokenCounter | None = None, with_ref: bool = True):
        self.loaded, self.counter, self.with_ref = loaded, counter, with_ref

    def __call__(self, items: list) -> dict:
        import torch

        batch = self.loaded.collate([it["chosen"] for it in items] + [it["rejected"] for it in items],
                                    padding_side="right")
        if self.with_ref:
            batch["ref_logps"] = torch.tensor([it["ref_logps"] for it in items], dtype=torch.float32)
        if self.counter is not None:
            self.counter.add(batch)
        return batch
