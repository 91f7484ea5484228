"""LLaVA-NeXT with the paper's pooled visual prefix (§3.3), as subclasses of transformers' public classes.

Stock LLaVA-NeXT ("anyres") encodes a base view (the whole image resized to the tower's size S) plus the
tiles of the image resized and padded to the best grid pinpoint; each view gives a (S/p)×(S/p) token
grid. The tiles' grids are stitched into one big grid, the padding rows/columns are cut off ("unpad"),
an ``image_newline`` token ends every row, and the base view's tokens come first.

Here (``spatial_pool_stride = 2``, the paper's setting), every view's grid — the four tiles *and* the
base view — is 2×2 average-pooled after the projector, before packing; the packing is the stock one on
the pooled grids. Pooling after the projector follows the original LLaVA-NeXT(-Video) code the paper
cites (``mm_projector`` then ``get_2dPool``). Pooling the base view too is our decision: the paper pools
"each tile", and the base view is a tile at tile resolution; not pooling it would keep 576 base tokens
per camera, more than the four pooled tiles together.

With ``image_grid_pinpoints = [[2S, 2S]]`` every camera image is cut into 2×2 tiles + the base view
(the paper's "four tiles"). Token count per image of size (H, W), g = ceil((S/p) / stride)::

    grid = 2g × 2g;  rows, cols = unpadded(grid, H, W)  (the stock unpad arithmetic)
    tokens = rows × (cols + 1) + g²        # +1: image_newline per row;  g²: the pooled base view

For a 1600×900 nuScenes image with the real tower (S = 336, p = 14, stride 2): g = 12, grid 24×24,
rows = 14, cols = 24 → 14 × 25 + 144 = 494 tokens (stock, unpooled: 28 × 49 + 576 = 1948).

The processor subclass computes the same count (:func:`pooled_token_count`), so placeholders and
features agree; the model's stock check raises on any mismatch. Custom ``model_type`` =
``llavida_llava_next``, registered with the Auto classes (:func:`register_auto_classes`), so
``from_pretrained`` of a saved preset (and trl's reference-model reload) gets these classes back.
"""

from __future__ import annotations

import torch
from huggingface_hub.dataclasses import strict
from transformers import (
    AutoConfig,
    AutoModel,
    AutoModelForImageTextToText,
    AutoProcessor,
    LlavaNextConfig,
    LlavaNextForConditionalGeneration,
    LlavaNextModel,
    LlavaNextProcessor,
)
from transformers.models.llava_next.modeling_llava_next import (
    LlavaNextPreTrainedModel,
    get_anyres_image_grid_shape,
    unpad_image,
)

from llavida_core.backbones.pooling import avg_pool_grid, pooled_grid

MODEL_TYPE = "llavida_llava_next"


@strict
class PooledLlavaNextConfig(LlavaNextConfig):
    """LLaVA-NeXT config plus the stride of the average pooling applied to every view's token grid."""

    model_type = MODEL_TYPE
    spatial_pool_stride: int = 2

    def __post_init__(self, **kwargs):
        # A stock `llava_next` config.json (the hub checkpoint) becomes this type: its weights are the same.
        kwargs.pop("model_type", None)
        super().__post_init__(**kwargs)


def pooled_grid_side(image_size: int, patch_size: int, stride: int) -> int:
    """Side of one view's token grid after pooling (the shared ceil-mode pooling of llavida_core)."""
    return pooled_grid(image_size // patch_size, image_size // patch_size, stride)[0]


def unpadded_shape(grid_h: int, grid_w: int, orig_h: int, orig_w: int) -> tuple[int, int]:
    """Rows and columns left of a (grid_h, grid_w) feature grid once the letterbox padding is cut off.

    The arithmetic of transformers' ``unpad_image`` (int(round(.., 7)) included), in plain integers.
    """
    if orig_w / orig_h > grid_w / grid_h:
        new_h = int(round(orig_h * (grid_w / orig_w), 7))
        return grid_h - 2 * ((grid_h - new_h) // 2), grid_w
    new_w = int(round(orig_w * (grid_h / orig_h), 7))
    return grid_h, grid_w - 2 * ((grid_w - new_w) // 2)


def best_grid(orig_h: int, orig_w: int, pinpoints, tile: int) -> tuple[int, int]:
    """Tiles (rows, cols) LLaVA-NeXT cuts an image into (its best-fitting grid pinpoint)."""
    from transformers.image_processing_utils import select_best_resolution

    height, width = select_best_resolution([orig_h, orig_w], [list(p) for p in pinpoints])
    return height // tile, width // tile


def pooled_token_count(orig_h: int, orig_w: int, *, image_size: int, patch_size: int, stride: int,
                       pinpoints) -> int:
    """Vision tokens (placeholders) of one image of size (orig_h, orig_w): see the module docstring."""
    g = pooled_grid_side(image_size, patch_size, stride)
    rows_t, cols_t = best_grid(orig_h, orig_w, pinpoints, image_size)
    rows, cols = unpadded_shape(rows_t * g, cols_t * g, orig_h, orig_w)
    return rows * (cols + 1) + g * g


def pool_views(features: torch.Tensor, stride: int) -> torch.Tensor:
    """(views, side², dim) token grids → (views, ceil(side / stride)², dim) by stride×stride average pooling."""
    side = round(features.shape[1] ** 0.5)
    if side * side != features.shape[1]:
        raise ValueError(f"a view has {features.shape[1]} tokens, not a square grid (use "
                         f"vision_feature_select_strategy 'default', which drops the CLS token)")
    return avg_pool_grid(features, side, side, stride)


class PooledLlavaNextModel(LlavaNextModel):
    """``LlavaNextModel`` whose ``pack_image_features`` pools every view's grid before packing."""

    config_class = PooledLlavaNextConfig
    config: PooledLlavaNextConfig

    def pack_image_features(self, image_features, image_sizes, vision_feature_select_strategy, image_newline=None):
        stride = self.config.spatial_pool_stride
        side = pooled_grid_side(self.config.vision_config.image_size, self.config.vision_config.patch_size, stride)
        new_image_features, feature_lens = [], []
        for image_idx, image_feature in enumerate(image_features):
            image_feature = pool_views(image_feature, stride)
            base_image_feature = image_feature[0]
            if image_feature.shape[0] > 1:
                tiles = image_feature[1:]
                rows, cols = get_anyres_image_grid_shape(image_sizes[image_idx], self.config.image_grid_pinpoints,
                                                         self.config.vision_config.image_size)
                # Stitch the tiles into one (dim, rows*side, cols*side) grid, as the stock packing does.
                grid = tiles.view(rows, cols, side, side, -1).permute(4, 0, 2, 1, 3).contiguous()
                grid = unpad_image(grid.flatten(1, 2).flatten(2, 3), image_sizes[image_idx])
                if image_newline is not None:
                    newline = image_newline[:, None, None].expand(*grid.shape[:-1], 1).to(grid.device, grid.dtype)
                    grid = torch.cat((grid, newline), dim=-1)
                image_feature = torch.cat((base_image_feature, grid.flatten(1, 2).transpose(0, 1)), dim=0)
            else:
                image_feature = base_image_feature
                if image_newline is not None:
                    image_feature = torch.cat((image_feature, image_newline[None].to(image_feature)), dim=0)
            new_image_features.append(image_feature)
            feature_lens.append(image_feature.size(0))
        device = image_features[0].device
        return new_image_features, torch.tensor(feature_lens, dtype=torch.long, device=device)


class PooledLlavaNextForConditionalGeneration(LlavaNextForConditionalGeneration):
    """``LlavaNextForConditionalGeneration`` built around :class:`PooledLlavaNextModel` (same weights)."""

    config_class = PooledLlavaNextConfig
    config: PooledLlavaNextConfig

    def __init__(self, config: PooledLlavaNextConfig):
        # The parent's __init__ hard-codes LlavaNextModel; build the same three parts around ours.
        LlavaNextPreTrainedModel.__init__(self, config)
        self.model = PooledLlavaNextModel(config)
        self.lm_head = torch.nn.Linear(config.text_config.hidden_size, config.text_config.vocab_size, bias=False)
        self.post_init()


class PooledLlavaNextProcessor(LlavaNextProcessor):
    """``LlavaNextProcessor`` whose placeholder count follows the pooled packing.

    ``spatial_pool_stride`` is saved with the processor; ``patch_size`` must be the tower's.
    """

    def __init__(self, image_processor=None, tokenizer=None, patch_size=None, vision_feature_select_strategy=None,
                 chat_template=None, image_token="<image>", num_additional_image_tokens=0,
                 spatial_pool_stride: int = 2, **kwargs):
        self.spatial_pool_stride = spatial_pool_stride
        super().__init__(image_processor, tokenizer, patch_size=patch_size,
                         vision_feature_select_strategy=vision_feature_select_strategy,
                         chat_template=chat_template, image_token=image_token,
                         num_additional_image_tokens=num_additional_image_tokens, **kwargs)

    def tile_size(self) -> int:
        """Side in pixels of one view (the tower's input size)."""
        crop = self.image_processor.crop_size
        if crop is not None and crop.get("height"):
            return int(crop["height"])
        size = self.image_processor.size
        return int(size.get("height") or size["shortest_edge"])

    def image_token_count(self, orig_height: int, orig_width: int) -> int:
        """Placeholders for one image of this size (== the pooled model's features for it)."""
        return pooled_token_count(orig_height, orig_width, image_size=self.tile_size(), patch_size=self.patch_size,
                                  stride=self.spatial_pool_stride, pinpoints=self.image_processor.image_grid_pinpoints)

    def replace_image_token(self, image_inputs: dict, image_idx: int, **kwargs) -> str:
        if self.vision_feature_select_strategy not in (None, "default"):
            raise ValueError("pooled LLaVA-NeXT needs vision_feature_select_strategy='default' (square grids)")
        image_size = image_inputs["image_sizes"][image_idx]
        if not isinstance(image_size, (list, tuple)):
            image_size = image_size.tolist()
        orig_height, orig_width = image_size
        return self.image_token * self.image_token_count(int(orig_height), int(orig_width))


def register_auto_classes() -> None:
    """Make the Auto classes resolve ``model_type = llavida_llava_next`` to these classes (idempotent).

    Also give the new model type LLaVA-NeXT's checkpoint key mapping: hub checkpoints (and transformers 5's
    own saves) use the v4 key layout (``language_model.model.*``), converted on load and back on save.
    """
    from transformers.conversion_mapping import (
        get_checkpoint_conversion_mapping,
        register_checkpoint_conversion_mapping,
    )

    for ours, stock in ((MODEL_TYPE, "llava_next"), (PooledLlavaNextModel.__name__, LlavaNextModel.__name__)):
        mapping = get_checkpoint_conversion_mapping(stock)
        if mapping is not None:
            register_checkpoint_conversion_mapping(ours, mapping, overwrite=True)
    AutoConfig.register(MODEL_TYPE, PooledLlavaNextConfig, exist_ok=True)
    AutoModel.register(PooledLlavaNextConfig, PooledLlavaNextModel, exist_ok=True)
    AutoModelForImageTextToText.register(PooledLlavaNextConfig, PooledLlavaNextForConditionalGeneration,
                                         exist_ok=True)
    AutoProcessor.register(PooledLlavaNextConfig, PooledLlavaNextProcessor, exist_ok=True)


register_auto_classes()
