"""The image-tiler interface: how a camera image becomes vision tokens.

A tiler is declarative: the backbone maps it onto its own image path (LLaVA-NeXT anyres grid pinpoints,
Qwen2.5-VL pixel budgets, InternVL dynamic tiles) and must make placeholder counts agree with it.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

_Side = Annotated[int, Field(ge=1, le=16)]  # tiles per side, pooling window


class Tiler(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    grid: tuple[_Side, _Side] = (1, 1)  # tiles (rows, cols) the image is cut into
    base_view: bool = False  # also encode the whole image at tile resolution
    pool: _Side = 1  # average pooling of each tile's token grid (pool x pool)
    description: str = ""

    @property
    def num_views(self) -> int:
        return self.grid[0] * self.grid[1] + int(self.base_view)


# The paper's setting (§3.3): 2x2 tiles + the base view, 2x2 average pooling of each tile's tokens.
PAPER_TILER = Tiler(name="anyres_2x2_pool2", grid=(2, 2), base_view=True, pool=2,
                    description="paper §3.3: 4 tiles + base view, 2x2 average pooling per tile")
IDENTITY_TILER = Tiler(name="identity", description="the whole image once, no pooling")
