"""Built-in plugin `qwen25vl`: the Qwen2.5-VL-7B-Instruct backbone and its ChatML template."""

from llavida_core.hookspecs import hookimpl
from llavida_plugins.qwen25vl.backbone import Qwen25VL, QwenChatTemplate


@hookimpl
def register_backbones(register):
    register(Qwen25VL())


@hookimpl
def register_templates(register):
    register(QwenChatTemplate())
