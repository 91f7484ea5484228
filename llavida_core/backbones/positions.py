"""Position schemes for the prefix-cached decoder (``LoadedBackbone.positions()``): building blocks for plugins.

The engine's default is 1-D (:class:`llavida_core.backbone.Positions`). The Qwen2-VL family's 3-D mrope
is here, for any plugin whose model has the public ``model.get_rope_index`` (Qwen2.5-VL uses it; a Qwen2-VL or
Qwen3-VL plugin would return it from its own ``positions()`` without a change to the core).
"""

from __future__ import annotations

from llavida_core.backbone import Positions


class RopeIndexPositions(Positions):
    """3-D mrope over the whole row (prefix + images) by the model's own ``get_rope_index``; decode tokens
    continue at ``text index + rope delta`` on all three axes, as in ``generate``. Rows without images (or a
    batch without ``mm_token_type_ids``) fall back to 1-D."""

    def __init__(self, model):
        # through a peft (LoRA) wrapper to the model itself: its inner model has get_rope_index
        base = model.get_base_model() if hasattr(model, "get_base_model") else model
        self.rope_index = base.model.get_rope_index

    def prompt(self, full_ids, full_mask, batch: dict):
        import torch

        if batch.get("image_grid_thw") is None or batch.get("mm_token_type_ids") is None:
            return super().prompt(full_ids, full_mask, batch)
        mm = batch["mm_token_type_ids"]
        full_mm = torch.cat([torch.zeros(mm.shape[0], full_ids.shape[1] - mm.shape[1], dtype=mm.dtype,
                                         device=mm.device), mm], dim=1)
        pos, delta = self.rope_index(full_ids, mm_token_type_ids=full_mm, image_grid_thw=batch.get("image_grid_thw"),
                                     video_grid_thw=batch.get("video_grid_thw"),
                                     second_per_grid_ts=batch.get("second_per_grid_ts"), attention_mask=full_mask)
        return pos, delta.to(full_ids.device).reshape(-1, 1)
