"""Moved: the generation engine is :mod:`llavida_core.modelio.engine` (below training and inference alike) and
the positions interface is :class:`llavida_core.backbone.Positions`. This name stays only because plugins were
told to subclass ``llavida_core.inference.engine.Positions`` (docs/writing-a-backbone-plugin.md)."""

from llavida_core.backbone import Positions

__all__ = ["Positions"]
