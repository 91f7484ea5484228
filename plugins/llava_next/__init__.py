"""Built-in plugin `llava_next`: the LLaVA-NeXT-LLaMA3-8B backbone and the LLaMA-3 chat template.

Importing this module stays light (no torch / transformers): the model code lives in ``pooling.py`` and
is imported by the backbone's methods.
"""

from llavida_core.hookspecs import hookimpl
from llavida_plugins.llava_next.backbone import LlavaNextBackbone
from llavida_plugins.llava_next.template import Llama3Template


@hookimpl
def register_backbones(register):
    register(LlavaNextBackbone())


@hookimpl
def register_templates(register):
    register(Llama3Template())
