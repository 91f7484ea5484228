"""InternVL-3.5-8B in the HF-native layout (``OpenGVLab/InternVL3_5-8B-HF``) as a llavida backbone.

The paper's visual prefix on InternVL
-------------------------------------
InternVL's processor already tiles: ``crop_to_patches`` cuts the image into the grid of 448 px tiles
whose aspect ratio is closest to the image's, with ``min_patches <= rows * cols <= max_patches``, and
adds a thumbnail (the whole image at 448 px) when there is more than one tile. ``min_patches =
max_patches = 4`` leaves the grids 1x4, 2x2 and 4x1; for a 16:9 camera image (and anything from 1:2.5
to 2.5:1) the closest is 2x2 — so the processor yields the paper's 2x2 tiles + base view exactly. The
paper's 2x2 average pooling of each view's token grid is InternVL's pixel shuffle
(``downsample_ratio = 0.5``): it folds every 2x2 block of 14 px patch features into one token (a
learned space-to-depth + MLP, rather than an average), so a 448 px view gives 32x32 patches → 256 LM
tokens, one per 28 x 28 px — the density of LLaVA-NeXT's pooled tiles. Per nuScenes image:
5 views x 256 = 1280 vision tokens, plus ``<img>`` / ``</img>`` (``identity``: no cropping, one
448 px view, 256 tokens). No pooling is added on top of the pixel shuffle.

``trust_remote_code`` stays off: this is transformers' own ``InternVLForConditionalGeneration``
(the ``-HF`` checkpoints), not the original remote-code layout.
"""

from __future__ import annotations

from llavida_core.backbone import BackboneOptions, ModuleKeys
from llavida_core.backbones.base import HFBackbone
from llavida_core.backbones.pooling import resolve_tiler
from llavida_core.backbones.tokenizer import qwen2_tokenizer
from llavida_core.template import ChatTemplate

SPECIAL_TOKENS = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<img>",
    "</img>",
    "<IMG_CONTEXT>",
    "<video>",
)
IMAGENET_MEAN, IMAGENET_STD = [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]


class InternVLChatTemplate(ChatTemplate):
    """InternVL-HF's ChatML template: each image is ``<IMG_CONTEXT>`` on its own line, no default system."""

    name = "internvl"
    image_placeholder = "<IMG_CONTEXT>\n"
    jinja = (
        "{% for message in messages %}<|im_start|>{{ message['role'] }}\n"
        "{% if message['content'] is string %}{{ message['content'] }}{% else %}"
        "{% for content in message['content'] %}"
        "{% if content['type'] == 'image' %}<IMG_CONTEXT>\n"
        "{% elif content['type'] == 'video' %}<video>\n"
        "{% elif content['type'] == 'text' %}{{ content['text'] }}{% endif %}{% endfor %}{% endif %}"
        "<|im_end|>\n{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
    )


class InternVLOptions(BackboneOptions):
    pass


PRESETS = {
    # tiles of 56 px (16 patches → 4 tokens after pixel shuffle); ~0.3 M parameters
    "test": {
        "vocab": 1500,
        "corpus": 400,
        "hidden": 64,
        "layers": 2,
        "heads": 4,
        "kv": 2,
        "ffn": 128,
        "head_dim": 16,
        "v_hidden": 32,
        "v_layers": 2,
        "v_heads": 2,
        "v_ffn": 64,
        "tile": 56,
    },
    # The size of Qwen2.5-VL's tiny (128 x 4, rope theta 1e4: why there), so `compare` sets like against like
    # and three fit its budget; tiles of 56 px (16 patches -> 4 tokens): the demo's 112x63 image at its own
    # resolution (docs/benchmarks.md "Backbone comparison").
    "tiny": {
        "vocab": 2048,
        "corpus": 1200,
        "hidden": 128,
        "layers": 4,
        "heads": 4,
        "kv": 2,
        "ffn": 256,
        "head_dim": 32,
        "v_hidden": 64,
        "v_layers": 2,
        "v_heads": 4,
        "v_ffn": 128,
        "tile": 56,
        "rope_theta": 1e4,
    },
}


class InternVL(HFBackbone):
    name = "internvl"
    checkpoint = "OpenGVLab/InternVL3_5-8B-HF"
    template = "internvl"
    options = InternVLOptions
    config_package = "llavida_plugins.internvl"
    config_file = "internvl.config.json"
    chat_template = InternVLChatTemplate()
    image_token = "<IMG_CONTEXT>"
    module_keys = ModuleKeys(
        vision=("model.vision_tower.",),
        projector=("model.multi_modal_projector.",),
        language=("model.language_model.", "lm_head."),
    )

    def model_class(self):
        from transformers import InternVLForConditionalGeneration

        return InternVLForConditionalGeneration

    # ------------------------------------------------------------ tiler → dynamic tiling
    @staticmethod
    def tiling(options: BackboneOptions) -> dict:
        """Image-processor settings for the options' tiler (see the module docstring). ``identity``: at most
        one tile, so no thumbnail — the image resized to one view."""
        tiler = resolve_tiler(options.tiler)
        views = tiler.grid[0] * tiler.grid[1]
        return {"crop_to_patches": True, "min_patches": views, "max_patches": views}

    def real_image_inputs(self, config: dict, images: list, options: BackboneOptions):
        from transformers import GotOcr2ImageProcessor

        tile = config["vision_config"]["image_size"][0]
        ip = GotOcr2ImageProcessor(size={"height": tile, "width": tile}, image_mean=IMAGENET_MEAN,
                                   image_std=IMAGENET_STD, **self.tiling(options))
        out = ip(images=images, return_tensors="pt")
        per_image = int(self.vision_tokens(config, images[0].size[::-1], options)["vision_tokens"])
        return {"pixel_values": out["pixel_values"]}, [per_image] * len(images), ("<img>", "</img>")

    def prepare_processor(self, processor, options: BackboneOptions):
        # On the processor itself, so trl and anything else calling it see the same token counts.
        for key, value in self.tiling(options).items():
            setattr(processor.image_processor, key, value)
        return processor

    def vision_tokens(self, config: dict, image_hw, options: BackboneOptions) -> dict:
        from transformers import GotOcr2ImageProcessor

        vision = config["vision_config"]
        tile, patch = vision["image_size"][0], vision["patch_size"][0]
        per_tile = int((tile // patch) ** 2 * config["downsample_ratio"] ** 2)
        tiling = self.tiling(options)
        ip = GotOcr2ImageProcessor(size={"height": tile, "width": tile}, **tiling)
        n_tiles = ip.get_number_of_image_patches(*image_hw, dict(tiling))
        return {"vision_tokens": n_tiles * per_tile, "placeholder_tokens": n_tiles * per_tile + 2}

    # ------------------------------------------------------------ presets
    def build_tokenizer(self, preset: str):
        special = {
            "start_image_token": "<img>",
            "end_image_token": "</img>",
            "context_image_token": "<IMG_CONTEXT>",
            "video_token": "<video>",
        }
        return qwen2_tokenizer(PRESETS[preset], extra_special_tokens=special, special_tokens=SPECIAL_TOKENS,
                               chat_template=self.chat_template.jinja)

    def build_processor(self, tokenizer, preset: str, options: BackboneOptions):
        from transformers import GotOcr2ImageProcessor, InternVLProcessor, InternVLVideoProcessor

        s = PRESETS[preset]
        size = {"height": s["tile"], "width": s["tile"]}
        image_processor = GotOcr2ImageProcessor(size=size, image_mean=IMAGENET_MEAN, image_std=IMAGENET_STD)
        video_processor = InternVLVideoProcessor(size=size, image_mean=IMAGENET_MEAN, image_std=IMAGENET_STD)
        processor = InternVLProcessor(
            image_processor=image_processor,
            tokenizer=tokenizer,
            video_processor=video_processor,
            image_seq_length=(s["tile"] // 14 // 2) ** 2,
            chat_template=self.chat_template.jinja,
        )
        return self.prepare_processor(processor, options)

    def preset_config(self, tokenizer, preset: str) -> dict:
        s = PRESETS[preset]
        ids = {t: tokenizer.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS}
        return {
            "text_config": {
                "model_type": "qwen3",
                "vocab_size": len(tokenizer),
                "hidden_size": s["hidden"],
                "intermediate_size": s["ffn"],
                "num_hidden_layers": s["layers"],
                "num_attention_heads": s["heads"],
                "num_key_value_heads": s["kv"],
                "head_dim": s["head_dim"],
                "max_position_embeddings": 8192,
                "rope_parameters": {"rope_type": "default", "rope_theta": s.get("rope_theta", 1e6)},
                "tie_word_embeddings": False,
                "eos_token_id": ids["<|im_end|>"],
                "pad_token_id": ids["<|endoftext|>"],
            },
            "vision_config": {
                "hidden_size": s["v_hidden"],
                "num_hidden_layers": s["v_layers"],
                "num_attention_heads": s["v_heads"],
                "intermediate_size": s["v_ffn"],
                "image_size": [s["tile"], s["tile"]],
                "patch_size": [14, 14],
                "use_mean_pooling": True,
                "norm_type": "layer_norm",
                "layer_scale_init_value": 0.1,
            },
            "image_token_id": ids["<IMG_CONTEXT>"],
            "image_seq_length": (s["tile"] // 14 // 2) ** 2,
            "downsample_ratio": 0.5,
            "projector_hidden_act": "gelu",
            "vision_feature_layer": -1,
            "vision_feature_select_strategy": "default",
            "tie_word_embeddings": False,
        }
