"""A third-party reward plugin (a test package, not shipped): shorter answers score higher.

Registered with ``load_registry(extra_plugins=[(brevity_reward, "brevity")])`` in-process, or with
``LLAVIDA_PLUGIN_MODULES=brevity_reward`` (and ``tests/`` on ``PYTHONPATH``) in a subprocess. It scores every
answer, parsed or not, so GRPO on the test preset's untrained model gets non-zero advantages.
"""

from llavida_core.hookspecs import hookimpl
from llavida_core.reward import Reward


class BrevityReward(Reward):
    name = "brevity"

    def __init__(self, per_chars: float = 100.0):
        self.per_chars = per_chars

    def configure(self, options):
        return BrevityReward(float(options.get("per_chars", self.per_chars)))

    def score(self, answer, target):
        return -len(answer.text or "") / self.per_chars


@hookimpl
def register_rewards(register):
    register(BrevityReward())
