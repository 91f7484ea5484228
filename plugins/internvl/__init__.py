"""Built-in plugin `internvl`: the InternVL-3.5-8B (HF-native layout) backbone and its ChatML template."""

from llavida_core.hookspecs import hookimpl
from llavida_plugins.internvl.backbone import InternVL, InternVLChatTemplate


@hookimpl
def register_backbones(register):
    register(InternVL())


@hookimpl
def register_templates(register):
    register(InternVLChatTemplate())
