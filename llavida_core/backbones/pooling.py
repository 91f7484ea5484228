"""Tilers mapped onto token counts, and the 2x2 average pooling of a vision-token grid (paper §3.3).

Token budget of a tiler, per camera image, when one view (a tile, or the base view, both at the tower's
resolution) encodes to ``T`` patch tokens: every view — the ``rows x cols`` tiles *and* the base view —
is average-pooled ``pool x pool`` (the llava_next plugin's reading of "each tile", see its docstring)::

    tokens(image) = (rows * cols + base_view) * T / pool**2

The paper's ``anyres_2x2_pool2`` gives ``5 * T / 4`` (LLaVA-NeXT 336 px, T = 576: 720, before the stock
unpadding and row-newline tokens); ``identity`` gives ``T``. In pixels: a pooled 2x2 token of 14 px patches
covers 28 x 28 px — exactly the density of Qwen2.5-VL's patch merger and InternVL's pixel shuffle, which is
how those plugins map the same intent onto their native controls (see their docstrings).
"""

from __future__ import annotations

import math

from llavida_core.errors import UserError
from llavida_core.tiler import PAPER_TILER, Tiler


def known_tiler(tiler: str | Tiler) -> Tiler | None:
    """The options' tiler as the object, or None for a name only the plugin registry knows. Tilers are looked up
    by name in the registry alone: ``Registry.backbone_options`` (the recipe, ``llavida predict``) puts the
    registered object into the options. The one name known here is the options' default, the paper's tiler,
    which options made in direct Python use (``backbone.preset("test")``) hold as a name, as a backbone knows
    its own chat template."""
    if isinstance(tiler, Tiler):
        return tiler
    return PAPER_TILER if tiler == PAPER_TILER.name else None


def resolve_tiler(tiler: str | Tiler) -> Tiler:
    """The options' tiler as the object (see :func:`known_tiler`); another name is a UserError that says where
    tilers are looked up."""
    found = known_tiler(tiler)
    if found is None:
        raise UserError(f"backbone option tiler: {tiler!r} is a name; tilers other than the default "
                        f"{PAPER_TILER.name!r} are looked up through the plugin registry "
                        f"(Registry.backbone_options)")
    return found


def tiler_token_budget(tiler: Tiler, view_tokens: int) -> int:
    """Vision tokens one image yields under ``tiler`` when one view encodes to ``view_tokens`` patch tokens."""
    return tiler.num_views * view_tokens // (tiler.pool ** 2)


def merged_pixel_budget(tiler: str | Tiler, view_pixels: int, min_pixels: int, *, patch: int = 14,
                        merge: int = 28) -> tuple[int, int]:
    """``(min_pixels, max_pixels)`` of a patch-merging image processor (the Qwen2-VL family: one token per
    ``merge`` x ``merge`` px) under ``tiler`` when one view is ``view_pixels`` square; a budget below
    ``min_pixels`` (a small view under a large pooling window: zero tokens) is a UserError."""
    tiler = resolve_tiler(tiler)
    high = tiler_token_budget(tiler, (view_pixels // patch) ** 2) * merge**2
    if high < max(min_pixels, merge**2):
        raise UserError(f"backbone option view_pixels {view_pixels} under tiler {tiler.name!r} gives a budget of "
                        f"{high} pixels, below min_pixels {min_pixels}: raise view_pixels")
    return min_pixels, high


def pooled_grid(height: int, width: int, pool: int) -> tuple[int, int]:
    """Grid size after ``pool x pool`` average pooling (ceil mode: a partial window still yields a token)."""
    return math.ceil(height / pool), math.ceil(width / pool)


def avg_pool_grid(features, height: int, width: int, pool: int):
    """Average-pool a flat token sequence laid out as a ``height x width`` grid.

    ``features``: ``(..., height * width, dim)`` → ``(..., ceil(h/pool) * ceil(w/pool), dim)``. Ceil mode
    with ``count_include_pad=False`` so a border window averages only real tokens.
    """
    import torch.nn.functional as F

    if pool == 1:
        return features
    lead = features.shape[:-2]
    dim = features.shape[-1]
    grid = features.reshape(-1, height, width, dim).permute(0, 3, 1, 2)
    pooled = F.avg_pool2d(grid, kernel_size=pool, stride=pool, ceil_mode=True, count_include_pad=False)
    return pooled.permute(0, 2, 3, 1).reshape(*lead, -1, dim)
