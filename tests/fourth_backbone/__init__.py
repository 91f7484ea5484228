"""A fourth backbone, written by following docs/writing-a-backbone-plugin.md: Qwen2-VL-2B-Instruct.

A test package, not shipped: ``tests/test_backbones_fourth.py`` registers it with
``load_registry(extra_plugins=[(fourth_backbone, "fourth")])`` and runs the conformance suite on it.
"""

from fourth_backbone.backbone import Qwen2VL, Qwen2VLTemplate
from llavida_core.hookspecs import hookimpl


@hookimpl
def register_backbones(register):
    register(Qwen2VL())


@hookimpl
def register_templates(register):
    register(Qwen2VLTemplate())
