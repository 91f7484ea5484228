"""LLaVA-NeXT-LLaMA3-8B (``llava-hf/llama3-llava-next-8b-hf``), the paper's main backbone.

Model: :mod:`llavida_plugins.llava_next.pooling` (stock LLaVA-NeXT classes subclassed so every view's
token grid is 2x2 average-pooled, paper §3.3). Tokenizer: LLaMA-3 is a byte-level BPE (tiktoken-style
split regex, no SentencePiece); the presets train one locally and wrap it as ``PreTrainedTokenizerFast``
with LLaMA-3's special tokens and header chat format, plus ``<image>`` and llava-hf's ``<pad>``.
Processor: ``LlavaNextProcessor`` (subclassed for the pooled placeholder count) around the real
``LlavaNextImageProcessor``.

Tiler mapping: a tiler with grid (rows, cols) and pool ``k`` becomes ``image_grid_pinpoints =
[[rows*S, cols*S]]`` (S = the tower's image size) and ``spatial_pool_stride = k``; LLaVA-NeXT always
encodes the base view, so tilers without one are refused.
"""

from __future__ import annotations

from typing import ClassVar

from llavida_core.backbone import BackboneOptions, ModuleKeys
from llavida_core.backbones.base import HFBackbone, HFLoadedBackbone
from llavida_core.backbones.pooling import resolve_tiler
from llavida_core.errors import UserError
from llavida_core.tiler import PAPER_TILER, Tiler
from llavida_plugins.llava_next.template import BOS, EOT, IMAGE, PAD, SPECIAL_TOKENS, Llama3Template

# Small configs of the real architecture (CLIP ViT + LLaMA; test keeps the 8B checkpoint's untied LM head).
PRESET_SIZES: dict[str, dict] = {
    "test": {"bpe_vocab": 1400,
             "text": {"hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2,
                      "num_attention_heads": 4, "num_key_value_heads": 2},
             "vision": {"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 2,
                        "num_attention_heads": 2, "image_size": 56, "patch_size": 14, "projection_dim": 32}},
    # The size of Qwen2.5-VL's tiny (128 x 4, rope theta 1e4: why there), so `compare` sets like against like
    # and three fit its budget; 56-px tiles: the demo's 112x63 image at its own resolution in the 2x2 grid
    # (112-px tiles upsampled it 2x: 4x the tower's patches, no new pixels). docs/benchmarks.md "Backbone
    # comparison".
    # Tied embeddings (as LLaMA-3.2-1B): LLaMA-3 writes a number as up to 3-digit tokens, and an untied head
    # trained from scratch did not learn to copy them (the demo's val L2 3.47 m, against 1.68 tied).
    "tiny": {"bpe_vocab": 2000, "rope_theta": 1e4, "tie_word_embeddings": True,
             "text": {"hidden_size": 128, "intermediate_size": 256, "num_hidden_layers": 4,
                      "num_attention_heads": 4, "num_key_value_heads": 2},
             "vision": {"hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2,
                        "num_attention_heads": 4, "image_size": 56, "patch_size": 14, "projection_dim": 64}},
}


def llama3_tokenizer(vocab: dict[str, int], merges: list[tuple[str, str]], chat_template: str | None = None):
    """A LLaMA-3-style tokenizer from a byte-level BPE: split regex, special tokens, BOS post-processor."""
    from tokenizers import AddedToken, Regex, Tokenizer, decoders, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    from llavida_core.backbones.tokenizer import LLAMA3_SPLIT_REGEX

    tok = Tokenizer(models.BPE(vocab=dict(vocab), merges=[tuple(m) for m in merges], ignore_merges=True))
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(LLAMA3_SPLIT_REGEX), behavior="isolated", invert=False),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
    ])
    tok.decoder = decoders.ByteLevel()
    # LLaMA-3's special tokens follow the BPE vocabulary, in its order (ids 128000.. in the real one).
    tok.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in SPECIAL_TOKENS])
    tok.post_processor = processors.Sequence([
        processors.ByteLevel(trim_offsets=False),
        processors.TemplateProcessing(single=f"{BOS} $A", pair=f"{BOS} $A {BOS} $B",
                                      special_tokens=[(BOS, tok.token_to_id(BOS))]),
    ])
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, bos_token=BOS, eos_token=EOT, unk_token=None,
                                   extra_special_tokens={"image_token": IMAGE}, chat_template=chat_template,
                                   model_input_names=["input_ids", "attention_mask"])
    fast.add_tokens([AddedToken(IMAGE, special=True, normalized=False)])
    fast.add_special_tokens({"pad_token": AddedToken(PAD, special=True, normalized=False)})
    fast.padding_side = "right"
    return fast


def tiler_settings(tiler: str | Tiler, tile_px: int) -> tuple[list[list[int]], int]:
    """``(image_grid_pinpoints, spatial_pool_stride)`` for a tiler (or the options' default name)."""
    tiler = resolve_tiler(tiler)
    if not tiler.base_view:
        raise UserError(f"backbone llava_next option tiler: {tiler.name!r} has no base view, but LLaVA-NeXT "
                        f"always encodes one; use a tiler with base_view (e.g. anyres_2x2_pool2)")
    rows, cols = tiler.grid
    return [[rows * tile_px, cols * tile_px]], int(tiler.pool)


class _DropMessage:
    """A logging filter dropping records that contain ``text``."""

    def __init__(self, text: str):
        self.text = text

    def filter(self, record) -> bool:
        return self.text not in record.getMessage()


class LlavaNextBackbone(HFBackbone):
    name = "llava_next"
    checkpoint = "llava-hf/llama3-llava-next-8b-hf"
    template = Llama3Template.name
    chat_template = Llama3Template()
    image_token = IMAGE
    config_file = "llava_next.config.json"
    config_package = "llavida_plugins.llava_next"
    options: ClassVar[type[BackboneOptions]] = BackboneOptions
    preset_sizes = PRESET_SIZES
    vocabulary = "llama3"
    # Real parameter-name prefixes (transformers 5). `image_newline` (the learned row-end embedding) is
    # part of the vision-language connector, so it trains with the projector.
    module_keys = ModuleKeys(
        vision=("model.vision_tower.",),
        projector=("model.multi_modal_projector.", "model.image_newline"),
        language=("model.language_model.", "lm_head."),
    )

    # ------------------------------------------------------------ model-specific parts
    def model_class(self):
        from llavida_plugins.llava_next.pooling import PooledLlavaNextForConditionalGeneration

        return PooledLlavaNextForConditionalGeneration

    def build_tokenizer(self, preset: str):
        from llavida_core.backbones.tokenizer import LLAMA3_SPLIT_REGEX, train_bpe, with_whole_numbers

        # every 1-3 digit group one token, as in LLaMA-3's own vocabulary
        vocab, merges = with_whole_numbers(*train_bpe(PRESET_SIZES[preset]["bpe_vocab"], split_regex=LLAMA3_SPLIT_REGEX))
        return llama3_tokenizer(vocab, merges, chat_template=self.chat_template.jinja)

    def build_processor(self, tokenizer, preset: str, options: BackboneOptions):
        from transformers import LlavaNextImageProcessor

        from llavida_plugins.llava_next.pooling import PooledLlavaNextProcessor

        vision = PRESET_SIZES[preset]["vision"]
        size = vision["image_size"]
        pinpoints, stride = tiler_settings(options.tiler, size)
        image_processor = LlavaNextImageProcessor(size={"shortest_edge": size}, crop_size={"height": size, "width": size},
                                                  image_grid_pinpoints=pinpoints, do_pad=True)
        return PooledLlavaNextProcessor(image_processor=image_processor, tokenizer=tokenizer,
                                        patch_size=vision["patch_size"], vision_feature_select_strategy="default",
                                        chat_template=self.chat_template.jinja, image_token=IMAGE,
                                        num_additional_image_tokens=1, spatial_pool_stride=stride)

    def preset_config(self, tokenizer, preset: str) -> dict:
        sizes = PRESET_SIZES[preset]
        vision = sizes["vision"]
        pinpoints, stride = tiler_settings(PAPER_TILER, vision["image_size"])
        tied = sizes.get("tie_word_embeddings", False)
        text = {"model_type": "llama", "vocab_size": len(tokenizer), "max_position_embeddings": 8192,
                "rms_norm_eps": 1e-5, "rope_parameters": {"rope_type": "default", "rope_theta": sizes.get("rope_theta", 500000.0)},
                "tie_word_embeddings": tied, "bos_token_id": tokenizer.convert_tokens_to_ids(BOS),
                "eos_token_id": tokenizer.convert_tokens_to_ids(EOT), "pad_token_id": tokenizer.pad_token_id,
                **sizes["text"]}
        return {"text_config": text,
                "vision_config": {"model_type": "clip_vision_model", "hidden_act": "quick_gelu", **vision},
                "image_token_index": tokenizer.convert_tokens_to_ids(IMAGE), "image_grid_pinpoints": pinpoints,
                "image_seq_length": (vision["image_size"] // vision["patch_size"]) ** 2,
                "vision_feature_layer": -2, "vision_feature_select_strategy": "default",
                "tie_word_embeddings": tied, "spatial_pool_stride": stride}

    def vision_tokens(self, config: dict, image_hw: tuple[int, int], options: BackboneOptions) -> dict:
        from llavida_plugins.llava_next.pooling import pooled_token_count

        vision = config["vision_config"]
        pinpoints, stride = tiler_settings(options.tiler, vision["image_size"])
        n = pooled_token_count(*image_hw, image_size=vision["image_size"], patch_size=vision["patch_size"],
                               stride=stride, pinpoints=pinpoints)
        return {"vision_tokens": n, "placeholder_tokens": n}

    def real_image_inputs(self, config: dict, images: list, options: BackboneOptions):
        from transformers import LlavaNextImageProcessor

        size = config["vision_config"]["image_size"]
        pinpoints, _ = tiler_settings(options.tiler, size)
        ip = LlavaNextImageProcessor(size={"shortest_edge": size}, crop_size={"height": size, "width": size},
                                     image_grid_pinpoints=pinpoints, do_pad=True)
        out = ip(images=images, return_tensors="pt")
        per_image = int(self.vision_tokens(config, images[0].size[::-1], options)["vision_tokens"])
        return {"pixel_values": out["pixel_values"], "image_sizes": out["image_sizes"]}, [per_image] * len(images), \
            ("", "")

    # ------------------------------------------------------------ tiler applied to loaded checkpoints
    def prepare_processor(self, processor, options: BackboneOptions):
        """A stock ``LlavaNextProcessor`` (the hub checkpoint) becomes the pooled one; the tiler sets the grid."""
        from transformers import LlavaNextProcessor

        from llavida_plugins.llava_next.pooling import PooledLlavaNextProcessor

        if not isinstance(processor, LlavaNextProcessor):
            raise UserError(f"backbone {self.name}: the checkpoint's processor is a {type(processor).__name__}, "
                            f"not a LlavaNextProcessor")
        if not isinstance(processor, PooledLlavaNextProcessor):
            processor = PooledLlavaNextProcessor(
                image_processor=processor.image_processor, tokenizer=processor.tokenizer,
                patch_size=processor.patch_size, vision_feature_select_strategy=processor.vision_feature_select_strategy,
                chat_template=processor.chat_template, image_token=processor.image_token,
                num_additional_image_tokens=processor.num_additional_image_tokens)
        pinpoints, stride = tiler_settings(options.tiler, processor.tile_size())
        processor.image_processor.image_grid_pinpoints = pinpoints
        processor.spatial_pool_stride = stride
        if not processor.chat_template:
            processor.chat_template = self.chat_template.jinja
        return processor

    def after_save(self, directory) -> None:
        """Save as a stock ``llava_next`` checkpoint that plain transformers loads (same weights, its key layout).

        ``spatial_pool_stride`` stays in config.json and processor_config.json: llavida loads the pooled classes
        from it; stock ``LlavaNextForConditionalGeneration`` ignores it and runs unpooled (docs/inference.md).
        """
        from llavida_core.io import read_json, write_json

        config = read_json(directory / "config.json", "model config")
        config.update(model_type="llava_next", architectures=["LlavaNextForConditionalGeneration"])
        write_json(directory / "config.json", config)
        processor = directory / "processor_config.json"
        if processor.is_file():
            data = read_json(processor, "processor config")
            data["processor_class"] = "LlavaNextProcessor"
            write_json(processor, data)

    def load(self, source: str, options: BackboneOptions | dict | None = None, *,
             quantization: str | None = None) -> HFLoadedBackbone:
        import logging

        # Our saves (and the hub's) say model_type "llava_next"; transformers warns that the pooled config
        # class differs, but it is the same architecture plus the stride.
        log = logging.getLogger("transformers.configuration_utils")
        quiet = _DropMessage(f"to instantiate a model of type `{self.model_class().config_class.model_type}`")
        log.addFilter(quiet)
        try:
            loaded = super().load(source, options, quantization=quantization)
        finally:
            log.removeFilter(quiet)
        return _tiled_model(loaded)

    def preset(self, name: str, *, seed: int = 0, options: BackboneOptions | dict | None = None) -> HFLoadedBackbone:
        return _tiled_model(super().preset(name, seed=seed, options=options))


def _tiled_model(loaded: HFLoadedBackbone) -> HFLoadedBackbone:
    """The model's grid and pooling set from the options' tiler, as its processor's (a preset's config is
    built with the paper's tiler; a checkpoint's with whatever it was saved with)."""
    config = loaded.model.config
    pinpoints, stride = tiler_settings(loaded.options.tiler, config.vision_config.image_size)
    config.image_grid_pinpoints = pinpoints
    config.spatial_pool_stride = stride
    return loaded


__all__ = ["LlavaNextBackbone", "llama3_tokenizer"]
