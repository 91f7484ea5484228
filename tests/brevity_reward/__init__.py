"""A third-party reward plugin (a test package, not shipped): shorter answers score higher.

Registered with ``load_registry(extra_plugins=[(brevity_reward, "brevity")])`` in-process, or with
``LLAVIDA_PLUGIN_MODULES=brevity_reward`` (and ``tests/`` on ``PYTHONPATH``) in a subprocess. It scores every
answer, parsed or not, so GRPO on the test preset's untrained model gets non-zero advantages.
"""

from pydantic import BaseModel, ConfigDict, Field

from llavida_core.hookspecs import hookimpl
from llavida_core.reward import Reward


class BrevityOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")

    per_chars: float = Field(100.0, gt=0.0, le=1e6, description="characters per point of penalty")


class BrevityReward(Reward):
    name = "brevity"
    options = BrevityOptions

    def __init__(self, per_chars: float = 100.0):
        self.per_chars = per_chars

    def configure(self, settings: BrevityOptions) -> "BrevityReward":
        bound = super().configure(settings)
        bound.per_chars = settings.per_chars
        return bound

    def score(self, answer, target):
        return -len(answer.text or "") / self.per_chars


@hookimpl
def register_rewards(register):
    register(BrevityReward())
