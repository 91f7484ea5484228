"""Hook specifications of llavida. This file only grows: never rename or drop a hook.

Every hook of a kind receives a ``register`` callback (the llm pattern). Call it once per object::

    @hookimpl
    def register_backbones(register):
        register(MyBackbone())

``register_commands(cli)`` receives the Typer app instead. Register cheap spec objects and commands: import
torch / transformers inside their loader methods and command bodies, since every CLI call (``--help`` too)
imports every plugin module.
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


@hookspec
def register_commands(cli):
    """Add commands to the Typer app ``cli`` (``cli.command(NAME)(fn)``, ``cli.add_typer(group, name=NAME)``).

    Called while the app is built, before the command line is parsed (the core plugin adds the built-in
    commands). Not a kind: nothing goes into the registry; a command reads it with
    ``llavida_core.cli.get_registry(ctx)``."""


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
