"""Built-in plugin `perception_bevformer`: the ``bevformer`` perception provider (evaluation-time objects
from a nuScenes detection-submission file, with a tracker for histories). See docs/perception.md."""

from llavida_core.hookspecs import hookimpl

from .provider import BEVFormerOptions, BEVFormerProvider

__all__ = ["BEVFormerOptions", "BEVFormerProvider"]


@hookimpl
def register_perception(register):
    register(BEVFormerProvider())
