"""Shared helpers of the inference tests: test presets (built once per backbone) and two encoded prompts."""

from __future__ import annotations

import numpy as np

CONSTANT = ("You are provided with one camera image captured from the ego-vehicle's front camera. <task> Plan a "
            "safe, feasible 3-second trajectory of 6 waypoints. </task> <meta action pool> STRAIGHT | VEER_LEFT "
            "</meta action pool>")
PER_SAMPLE = ("The current state information of the ego-vehicle is: speed 1.00 m/s.",
              ("The current state information of the ego-vehicle is: speed 12.50 m/s, acceleration 0.30 m/s^2; "
              "car at (1.00, 22.00) with velocity (0.00, 3.10) m/s."))
BACKBONES = ("qwen25vl", "internvl", "llava_next")
_MEMO: dict = {}


def _image(seed: int):
    from PIL import Image

    rng = np.random.default_rng(seed)
    return Image.fromarray((rng.random((90, 160, 3)) * 255).astype("uint8"))


def schema_first(text: str) -> list[dict]:
    return [{"role": "user", "content": [{"type": "text", "text": CONSTANT}, {"type": "image"},
                                         {"type": "text", "text": text}]}]


def loaded_and_items(name: str, dtype: str = "float32"):
    """A test preset (built once per backbone) cast to ``dtype``, and two encoded schema_first prompts."""
    import torch

    from llavida_core.plugins import load_registry

    if name not in _MEMO:
        loaded = load_registry().backbone(name).preset("test")
        items = [loaded.encode(schema_first(t), [_image(i)]) for i, t in enumerate(PER_SAMPLE)]
        _MEMO[name] = (loaded, items)
    loaded, items = _MEMO[name]
    dt = getattr(torch, dtype)
    loaded.model.to(dt)
    for it in items:
        for k, v in it.inputs.items():
            if v.is_floating_point():
                it.inputs[k] = v.to(dt)
    return loaded, items


def reference_logits(loaded, item):
    import torch

    with torch.no_grad():
        return loaded.model(**item.inputs).logits[0, -1].float()
