"""Built-in plugin `core`: the CLI's commands, the image tilers, the `l2`, `collision`, `format`, `drivable` and
`pdms` rewards and the `rule` and `model` meta-action labelers."""

import importlib

from llavida_core.data.labelers import RuleLabeler
from llavida_core.data.model_labeler import ModelLabeler
from llavida_core.hookspecs import hookimpl
from llavida_core.map_rewards import DrivableReward, PDMSReward
from llavida_core.reward import CollisionReward, FormatReward, L2Reward
from llavida_core.tiler import IDENTITY_TILER, PAPER_TILER

# Each module's `register(app)` declares its commands the one way: `app.command(NAME)(function)` or
# `app.add_typer(group, name=NAME)`, the functions at module level. This order is the order of `--help`.
COMMAND_MODULES = (
    "llavida_core.commands.plugins_cmd",
    "llavida_core.commands.backbones_cmd",
    "llavida_core.commands.data_cmd",
    "llavida_core.commands.evaluate_cmd",
    "llavida_core.commands.bench_cmd",
    "llavida_core.commands.train_cmd",
    "llavida_core.commands.experiments_cmd",
    "llavida_core.commands.perception_cmd",
    "llavida_core.commands.synth_cmd",
    "llavida_core.commands.predict_cmd",
    "llavida_core.commands.config_cmd",
    "llavida_core.commands.labeler_cmd",
)


@hookimpl
def register_commands(cli):
    for module in COMMAND_MODULES:
        importlib.import_module(module).register(cli)


@hookimpl
def register_tilers(register):
    register(PAPER_TILER)
    register(IDENTITY_TILER)


@hookimpl
def register_rewards(register):
    register(L2Reward())
    register(CollisionReward())
    register(FormatReward())
    register(DrivableReward())
    register(PDMSReward())


@hookimpl
def register_labelers(register):
    register(RuleLabeler())
    register(ModelLabeler())
