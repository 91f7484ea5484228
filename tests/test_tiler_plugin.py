"""Tilers are a live plugin kind: a third party's tiler, chosen by name in ``backbone_options``, drives all three
backbones' image paths (tests/grid3_tiler: 3x3 tiles + base view, 3x3 pooling)."""

from __future__ import annotations

import grid3_tiler
import numpy as np
import pytest
import torch
from PIL import Image

from llavida_core.backbones.encoding import model_inputs
from llavida_core.errors import UserError
from llavida_core.plugins import load_registry


@pytest.fixture(scope="module")
def reg():
    return load_registry(extra_plugins=[(grid3_tiler, "grid3")])


def _image():
    return Image.fromarray(np.random.default_rng(0).integers(0, 255, (900, 1600, 3), dtype=np.uint8))


@pytest.mark.parametrize("name", ["qwen25vl", "internvl", "llava_next"])
def test_a_third_party_tiler_by_name_sets_the_tokens_and_tiles(reg, name):
    spec = reg.backbone(name)
    counts = {}
    for tiler in ("anyres_2x2_pool2", "grid3_pool3"):
        options = reg.backbone_options(spec, {"tiler": tiler})
        assert options.tiler is reg.tiler(tiler)  # the registered object, looked up by name
        loaded = spec.preset("test", options=options)
        enc = loaded.encode([{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "Plan."}]}],
                            [_image()])
        image_id = loaded.tokenizer.convert_tokens_to_ids(loaded.image_token)
        counts[tiler] = int((enc.inputs["input_ids"] == image_id).sum())
        # what inspect / the latency benchmarks compute from the options is what the processor produced
        assert counts[tiler] == spec.vision_tokens(loaded.model.config.to_dict(), (900, 1600), loaded.options)[
            "vision_tokens"]
        with torch.no_grad():  # the model takes the features of every tile
            assert torch.isfinite(loaded.model(**model_inputs(enc.inputs)).logits).all()
        if name != "qwen25vl":  # tile-based towers: 3 x 3 tiles + the base view
            views = enc.inputs["pixel_values"].shape[-4]
            assert views == (10 if tiler == "grid3_pool3" else 5)
    assert counts["grid3_pool3"] != counts["anyres_2x2_pool2"]


def test_an_unknown_tiler_is_one_line_listing_the_registered_ones(reg):
    with pytest.raises(UserError, match=r"unknown tiler 'grid9'; known: anyres_2x2_pool2, grid3_pool3, identity"):
        reg.backbone_options(reg.backbone("qwen25vl"), {"tiler": "grid9"})
    plain = load_registry()
    with pytest.raises(UserError, match="unknown tiler 'grid3_pool3'"):
        plain.backbone_options(plain.backbone("qwen25vl"), {"tiler": "grid3_pool3"})


def test_the_recipe_resolves_the_tiler_through_the_registry(reg, tmp_path):
    from llavida_core.config import resolve
    from llavida_core.training.pipeline import Context
    from llavida_core.training.stages import Runtime, check_run

    cfg = resolve(overrides={"backbone": "internvl", "preset": "test", "backbone_options": {"tiler": "grid3_pool3"}})
    check_run(cfg, reg)
    with pytest.raises(UserError, match="unknown tiler"):
        check_run(cfg, load_registry())  # refused before any stage, without the plugin
    rt = Runtime(Context(tmp_path / "run", cfg), reg)
    assert rt.backbone_options.tiler.name == "grid3_pool3"
    assert rt.initial_model().processor.image_processor.max_patches == 9
