"""A third-party chat-template plugin (a test package, not shipped): Qwen2.5-VL's ChatML with a driving
system prompt instead of "You are a helpful assistant.".

Registered with ``load_registry(extra_plugins=[(planner_template, "planner")])``.
"""

from llavida_core.hookspecs import hookimpl
from llavida_plugins.qwen25vl.backbone import QwenChatTemplate

SYSTEM = "You are the trajectory planner of an autonomous vehicle."


class PlannerTemplate(QwenChatTemplate):
    name = "qwen25vl_planner"
    jinja = QwenChatTemplate.jinja.replace("You are a helpful assistant.", SYSTEM)


@hookimpl
def register_templates(register):
    register(PlannerTemplate())
