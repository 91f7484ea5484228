"""Training data: encoded samples (:mod:`llavida_core.modelio.samples`) as a dataset, and the batches of SFT and TPO."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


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
    """Right-padded batch + per-token ``loss_weights`` from the span ids, λ on meta-action/trajectory read from
    ``args.lambda_weight`` (the stage's :class:`~llavida_core.training.trainers.SFTArguments`, as the trainers
    read theirs)."""

    def __init__(self, loaded, args, counter: TokenCounter | None = None):
        self.loaded, self.args, self.counter = loaded, args, counter

    def __call__(self, items: list) -> dict:
        from llavida_core.training.loss import span_weights

        batch = self.loaded.collate(items, padding_side="right")
        batch["loss_weights"] = span_weights(batch["span_ids"], batch["labels"], self.args.lambda_weight)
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
