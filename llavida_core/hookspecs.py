"""Hook specifications of llavida. This file only grows: never rename or drop a hook.

Every hook receives a ``register`` callback (the llm pattern). Call it once per object::

    @hookimpl
    def register_backbones(register):
        register(MyBackbone())

Register cheap spec objects: import torch / transformers inside their loader methods, since every CLI
call imports every plugin module.
"""

import pluggy

hookspec = pluggy.HookspecMarker("llavida")
hookimpl = pluggy.HookimplMarker("llavida")


@hookspec
def register_backbones(register):
    """Register :class:`llavida_core.backbone.Backbone` objects (kind ``backbone``)."""


@hookspec
def register_templates(register):
    """Register :class:`llavida_core.template.ChatTemplate` objects (kind ``template``)."""


@hookspec
def register_tilers(register):
    """Register :class:`llavida_core.tiler.Tiler` objects (kind ``tiler``)."""


@hookspec
def register_perception(register):
    """Register :class:`llavida_core.perception.PerceptionProvider` objects (kind ``perception``)."""


@hookspec
def register_rewards(register):
    """Register :class:`llavida_core.reward.Reward` objects (kind ``reward``)."""


@hookspec
def register_labelers(register):
    """Register :class:`llavida_core.labeler.MetaActionLabeler` objects (kind ``labeler``)."""


# kind -> hook name; the registry walks this table, so a new kind is one line here, one in KIND_TYPES, and its
# hookspec.
KIND_HOOKS = {
    "backbone": "register_backbones",
    "template": "register_templates",
    "tiler": "register_tilers",
    "perception": "register_perception",
    "reward": "register_rewards",
    "labeler": "register_labelers",
}

# kind -> "module:Class" every object registered as that kind must be an instance of (imported when checked).
KIND_TYPES = {
    "backbone": "llavida_core.backbone:Backbone",
    "template": "llavida_core.template:ChatTemplate",
    "tiler": "llavida_core.tiler:Tiler",
    "perception": "llavida_core.perception:PerceptionProvider",
    "reward": "llavida_core.reward:Reward",
    "labeler": "llavida_core.labeler:MetaActionLabeler",
}
