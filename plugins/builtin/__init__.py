"""Built-in plugin `core`: the image tilers, the `l2`, `collision`, `format`, `drivable` and `pdms` rewards and
the `rule` and `model` meta-action labelers."""

from llavida_core.data.labelers import RuleLabeler
from llavida_core.data.model_labeler import ModelLabeler
from llavida_core.hookspecs import hookimpl
from llavida_core.map_rewards import DrivableReward, PDMSReward
from llavida_core.reward import CollisionReward, FormatReward, L2Reward
from llavida_core.tiler import IDENTITY_TILER, PAPER_TILER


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
