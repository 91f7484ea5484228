"""Qwen2.5-VL-7B-Instruct (``Qwen/Qwen2.5-VL-7B-Instruct``) as a llavida backbone.

The paper's visual prefix on a native-resolution model
------------------------------------------------------
LLaVA-NeXT cuts each camera image into 2x2 tiles + a base view, encodes each at the tower's resolution
``S`` (14 px patches, ``T = (S/14)**2`` tokens) and average-pools each grid 2x2 (paper §3.3), so one LM
token covers 28 x 28 px of a tile. Qwen2.5-VL has no tiles: it encodes the image at its own aspect ratio
and its patch merger fuses 2x2 patches of 14 px, so one LM token *already* covers 28 x 28 px — the merger
is the learned counterpart of the paper's pooling, and we add no extra pooling (it would halve the
resolution again). What remains of the intent is the token budget, which we map onto the image
processor's native resolution control::

    budget  = tiler_token_budget(tiler, T = (view_pixels / 14)**2)   # 2x2 tiles + base, pooled 2x2
    max_pixels = budget * 28**2

With ``view_pixels = 336`` (LLaVA-NeXT's tile, for parity across backbones) the budget is 5 * 576 / 4 =
720 tokens and ``smart_resize`` picks the largest 28-multiple size of the image's aspect ratio within it:
a 1600x900 nuScenes image becomes 980x560 → 35x20 = 700 tokens (``identity``: budget 576 → 896x504,
32x18 = 576 tokens). The setting lives on the processor (``image_processor.size``), so trl and any
code calling the processor directly see the same token counts.
"""

from __future__ import annotations

from pydantic import Field, model_validator

from llavida_core.backbone import BackboneOptions, ModuleKeys
from llavida_core.backbones.base import HFBackbone, HFLoadedBackbone
from llavida_core.backbones.pooling import known_tiler, merged_pixel_budget
from llavida_core.backbones.tokenizer import qwen2_tokenizer
from llavida_core.template import ChatTemplate

PATCH_PIXELS = 14
MERGE_PIXELS = 28  # 14 px patches merged 2x2
SPECIAL_TOKENS = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|object_ref_start|>",
    "<|object_ref_end|>",
    "<|box_start|>",
    "<|box_end|>",
    "<|quad_start|>",
    "<|quad_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|vision_pad|>",
    "<|image_pad|>",
    "<|video_pad|>",
)


class QwenChatTemplate(ChatTemplate):
    """Qwen2.5-VL's own ChatML template (default system prompt, images as vision_start/pad/end)."""

    name = "qwen25vl"
    image_placeholder = "<|vision_start|><|image_pad|><|vision_end|>"
    jinja = (
        "{% for message in messages %}{% if loop.first and message['role'] != 'system' %}"
        "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}"
        "<|im_start|>{{ message['role'] }}\n"
        "{% if message['content'] is string %}{{ message['content'] }}<|im_end|>\n"
        "{% else %}{% for content in message['content'] %}"
        "{% if content['type'] == 'image' or 'image' in content or 'image_url' in content %}"
        "<|vision_start|><|image_pad|><|vision_end|>"
        "{% elif content['type'] == 'video' or 'video' in content %}<|vision_start|><|video_pad|><|vision_end|>"
        "{% elif 'text' in content %}{{ content['text'] }}{% endif %}{% endfor %}<|im_end|>\n{% endif %}"
        "{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
    )


class QwenOptions(BackboneOptions):
    # side of one tiler view; T = (view_pixels / 14)**2 anchors the token budget (28 px: one merged token)
    view_pixels: int = Field(336, ge=MERGE_PIXELS, le=4096)
    min_pixels: int = Field(56 * 56, ge=MERGE_PIXELS**2, le=4096 * 4096)

    @model_validator(mode="after")
    def _budget(self):
        tiler = known_tiler(self.tiler)
        if tiler is not None:  # None: a registry name, checked when Registry.backbone_options puts it in
            merged_pixel_budget(tiler, self.view_pixels, self.min_pixels)
        return self


PRESETS = {
    # text hidden 64 / 2 layers / 4 heads (2 KV), vision hidden 32 / 2 layers: ~0.34 M parameters
    "test": {
        "vocab": 1500,
        "corpus": 400,
        "hidden": 64,
        "layers": 2,
        "heads": 4,
        "kv": 2,
        "ffn": 128,
        "v_hidden": 32,
        "v_depth": 2,
        "v_heads": 2,
        "v_ffn": 64,
        "mrope": [2, 3, 3],
    },
    # ~1.2 M parameters: the demo and benchmarks. Narrow on purpose: on 2 CPU cores the samples seen in the
    # demo's minutes decide what it learns, and 128 x 4 sees ~2x the samples of 256 x 4 (docs/benchmarks.md).
    "tiny": {
        "vocab": 2048,
        "corpus": 1200,
        "hidden": 128,
        "layers": 4,
        "heads": 4,
        "kv": 2,
        "ffn": 256,
        "v_hidden": 64,
        "v_depth": 2,
        "v_heads": 4,
        "v_ffn": 128,
        "mrope": [4, 6, 6],
        # 16 rotary frequencies (head_dim 32): at theta 1e6 only ~3 turn within a 400-token prompt, too few
        # to copy a digit from exactly 10 tokens back; 1e4 keeps more of them fast (docs/benchmarks.md).
        "rope_theta": 1e4,
    },
}


class QwenLoaded(HFLoadedBackbone):
    def positions(self):
        """3-D mrope (the model's ``get_rope_index``) for the prefix-cached decoder."""
        from llavida_core.backbones.positions import RopeIndexPositions

        return RopeIndexPositions(self.model)


class Qwen25VL(HFBackbone):
    name = "qwen25vl"
    checkpoint = "Qwen/Qwen2.5-VL-7B-Instruct"
    template = "qwen25vl"
    options = QwenOptions
    config_package = "llavida_plugins.qwen25vl"
    config_file = "qwen25vl.config.json"
    chat_template = QwenChatTemplate()
    image_token = "<|image_pad|>"
    token_type_ids = True  # get_rope_index reads which positions are image tokens
    loaded_class = QwenLoaded
    module_keys = ModuleKeys(
        vision=("model.visual.",),
        projector=("model.visual.merger.",),
        language=("model.language_model.", "lm_head."),
    )

    def model_class(self):
        from transformers import Qwen2_5_VLForConditionalGeneration

        return Qwen2_5_VLForConditionalGeneration

    # ------------------------------------------------------------ tiler → pixel budget
    def pixel_budget(self, options: QwenOptions) -> tuple[int, int]:
        """``(min_pixels, max_pixels)`` of the image processor under the options' tiler."""
        return merged_pixel_budget(options.tiler, options.view_pixels, options.min_pixels, patch=PATCH_PIXELS,
                                   merge=MERGE_PIXELS)

    def real_image_inputs(self, config: dict, images: list, options: QwenOptions):
        from types import SimpleNamespace

        from transformers import Qwen2VLImageProcessor

        holder = self.prepare_processor(SimpleNamespace(image_processor=Qwen2VLImageProcessor()), options)
        out = holder.image_processor(images=images, return_tensors="pt")
        merge = config["vision_config"]["spatial_merge_size"]
        counts = [int(g.prod()) // merge ** 2 for g in out["image_grid_thw"]]
        return {"pixel_values": out["pixel_values"], "image_grid_thw": out["image_grid_thw"]}, counts, ("", "")

    def prepare_processor(self, processor, options: QwenOptions):
        from transformers.image_utils import SizeDict

        lo, hi = self.pixel_budget(options)
        processor.image_processor.size = SizeDict(shortest_edge=lo, longest_edge=hi)
        return processor

    def vision_tokens(self, config: dict, image_hw, options: QwenOptions) -> dict:
        from transformers.models.qwen2_vl.image_processing_qwen2_vl import smart_resize

        vision = config["vision_config"]
        factor = vision["patch_size"] * vision["spatial_merge_size"]
        lo, hi = self.pixel_budget(options)
        h, w = smart_resize(*image_hw, factor=factor, min_pixels=lo, max_pixels=hi)
        n = (h // factor) * (w // factor)
        return {"vision_tokens": n, "placeholder_tokens": n}  # vision_start/end are template text

    # ------------------------------------------------------------ presets
    def build_tokenizer(self, preset: str):
        special = {
            "image_token": "<|image_pad|>",
            "video_token": "<|video_pad|>",
            "vision_bos_token": "<|vision_start|>",
            "vision_eos_token": "<|vision_end|>",
        }
        return qwen2_tokenizer(PRESETS[preset], extra_special_tokens=special, special_tokens=SPECIAL_TOKENS,
                               chat_template=self.chat_template.jinja)

    def build_processor(self, tokenizer, preset: str, options: QwenOptions):
        from transformers import Qwen2_5_VLProcessor, Qwen2VLImageProcessor
        from transformers.models.qwen2_vl.video_processing_qwen2_vl import Qwen2VLVideoProcessor

        processor = Qwen2_5_VLProcessor(
            image_processor=Qwen2VLImageProcessor(),
            tokenizer=tokenizer,
            video_processor=Qwen2VLVideoProcessor(),
            chat_template=self.chat_template.jinja,
        )
        return self.prepare_processor(processor, options)

    def preset_config(self, tokenizer, preset: str) -> dict:
        s = PRESETS[preset]
        ids = {t: tokenizer.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS}
        return {
            "text_config": {
                "vocab_size": len(tokenizer),
                "hidden_size": s["hidden"],
                "intermediate_size": s["ffn"],
                "num_hidden_layers": s["layers"],
                "num_attention_heads": s["heads"],
                "num_key_value_heads": s["kv"],
                "max_position_embeddings": 8192,
                "rope_parameters": {"rope_type": "default", "rope_theta": s.get("rope_theta", 1e6),
                                    "mrope_section": s["mrope"]},
                "tie_word_embeddings": False,
                "bos_token_id": None,
                "eos_token_id": ids["<|im_end|>"],
                "pad_token_id": ids["<|endoftext|>"],
            },
            "vision_config": {
                "depth": s["v_depth"],
                "hidden_size": s["v_hidden"],
                "intermediate_size": s["v_ffn"],
                "num_heads": s["v_heads"],
                "out_hidden_size": s["hidden"],
                "patch_size": 14,
                "spatial_merge_size": 2,
                "temporal_patch_size": 2,
                "window_size": 112,
                "fullatt_block_indexes": [s["v_depth"] - 1],
            },
            "image_token_id": ids["<|image_pad|>"],
            "video_token_id": ids["<|video_pad|>"],
            "vision_start_token_id": ids["<|vision_start|>"],
            "vision_end_token_id": ids["<|vision_end|>"],
            "tie_word_embeddings": False,
        }
