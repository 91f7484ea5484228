"""Qwen2-VL-2B-Instruct: Qwen2.5-VL's predecessor (no window attention, LayerNorm vision blocks, tied head).

Tiler mapping: as the qwen25vl plugin — the patch merger gives one LM token per 28 x 28 px, so the
paper's tiler sets a token budget (``max_pixels``) and no extra pooling is added.
"""

from __future__ import annotations

from pydantic import Field

from llavida_core.backbone import BackboneOptions, ModuleKeys
from llavida_core.backbones.base import HFBackbone
from llavida_core.backbones.pooling import merged_pixel_budget
from llavida_core.backbones.tokenizer import QWEN2_SPLIT_REGEX, train_bpe
from llavida_core.template import ChatTemplate

SPECIAL_TOKENS = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
)


class Qwen2VLTemplate(ChatTemplate):
    name = "qwen2vl_fourth"
    image_placeholder = "<|vision_start|><|image_pad|><|vision_end|>"
    jinja = (
        "{% for message in messages %}{% if loop.first and message['role'] != 'system' %}"
        "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}"
        "<|im_start|>{{ message['role'] }}\n"
        "{% if message['content'] is string %}{{ message['content'] }}<|im_end|>\n"
        "{% else %}{% for content in message['content'] %}"
        "{% if content['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>"
        "{% elif content['type'] == 'text' %}{{ content['text'] }}{% endif %}{% endfor %}<|im_end|>\n{% endif %}"
        "{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
    )


class Qwen2VLOptions(BackboneOptions):
    view_pixels: int = Field(336, ge=28, le=4096)  # one merged token is 28 px


PRESETS = {
    "test": {
        "vocab": 1500,
        "hidden": 64,
        "layers": 2,
        "heads": 4,
        "ffn": 128,
        "v_dim": 32,
        "v_depth": 2,
        "mrope": [2, 3, 3],
    },
    "tiny": {
        "vocab": 2048,
        "hidden": 192,
        "layers": 3,
        "heads": 4,
        "ffn": 384,
        "v_dim": 64,
        "v_depth": 2,
        "mrope": [4, 10, 10],
    },
}


class Qwen2VL(HFBackbone):
    name = "qwen2vl_fourth"
    checkpoint = "Qwen/Qwen2-VL-2B-Instruct"
    template = "qwen2vl_fourth"
    options = Qwen2VLOptions
    config_package = "fourth_backbone"
    config_file = "qwen2vl.config.json"
    chat_template = Qwen2VLTemplate()
    image_token = "<|image_pad|>"
    module_keys = ModuleKeys(
        vision=("model.visual.",),
        projector=("model.visual.merger.",),
        language=("model.language_model.", "lm_head."),
    )

    def model_class(self):
        from transformers import Qwen2VLForConditionalGeneration

        return Qwen2VLForConditionalGeneration

    def _max_pixels(self, options) -> int:
        return merged_pixel_budget(options.tiler, options.view_pixels, 56 * 56)[1]

    def prepare_processor(self, processor, options):
        from transformers.image_utils import SizeDict

        processor.image_processor.size = SizeDict(
            shortest_edge=56 * 56, longest_edge=self._max_pixels(options)
        )
        return processor

    def vision_tokens(self, config, image_hw, options) -> dict:
        from transformers.models.qwen2_vl.image_processing_qwen2_vl import smart_resize

        h, w = smart_resize(*image_hw, factor=28, min_pixels=56 * 56, max_pixels=self._max_pixels(options))
        return {"vision_tokens": (h // 28) * (w // 28), "placeholder_tokens": (h // 28) * (w // 28)}

    def build_tokenizer(self, preset):
        from tokenizers import AddedToken
        from transformers import Qwen2Tokenizer

        vocab, merges = train_bpe(PRESETS[preset]["vocab"], split_regex=QWEN2_SPLIT_REGEX)
        tok = Qwen2Tokenizer(
            vocab=dict(vocab),
            merges=list(merges),
            unk_token=None,
            eos_token="<|im_end|>",
            pad_token="<|endoftext|>",
            extra_special_tokens={"image_token": "<|image_pad|>", "video_token": "<|video_pad|>"},
        )
        tok.add_tokens([AddedToken(t, special=True) for t in SPECIAL_TOKENS])
        return tok

    def build_processor(self, tokenizer, preset, options):
        from transformers import Qwen2VLImageProcessor, Qwen2VLProcessor
        from transformers.models.qwen2_vl.video_processing_qwen2_vl import Qwen2VLVideoProcessor

        processor = Qwen2VLProcessor(
            image_processor=Qwen2VLImageProcessor(),
            tokenizer=tokenizer,
            video_processor=Qwen2VLVideoProcessor(),
        )
        return self.prepare_processor(processor, options)

    def preset_config(self, tokenizer, preset) -> dict:
        s = PRESETS[preset]
        ids = {t: tokenizer.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS}
        return {
            "text_config": {
                "vocab_size": len(tokenizer),
                "hidden_size": s["hidden"],
                "intermediate_size": s["ffn"],
                "num_hidden_layers": s["layers"],
                "num_attention_heads": s["heads"],
                "num_key_value_heads": 2,
                "rope_parameters": {"rope_type": "default", "rope_theta": 1e6, "mrope_section": s["mrope"]},
                "eos_token_id": ids["<|im_end|>"],
                "pad_token_id": ids["<|endoftext|>"],
                "tie_word_embeddings": True,
            },
            "vision_config": {
                "depth": s["v_depth"],
                "embed_dim": s["v_dim"],
                "hidden_size": s["hidden"],
                "mlp_ratio": 2,
                "num_heads": 2,
                "patch_size": 14,
                "spatial_merge_size": 2,
                "temporal_patch_size": 2,
            },
            "image_token_id": ids["<|image_pad|>"],
            "video_token_id": ids["<|video_pad|>"],
            "vision_start_token_id": ids["<|vision_start|>"],
            "vision_end_token_id": ids["<|vision_end|>"],
            "tie_word_embeddings": True,
        }
