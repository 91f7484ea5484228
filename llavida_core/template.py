"""The chat-template interface: a model's own conversation format, and where the answer sits in it."""

from __future__ import annotations

import abc
from typing import ClassVar


class ChatTemplate(abc.ABC):
    """Renders generic messages (see :mod:`llavida_core.backbone`) as the model's chat template does.

    ``jinja`` is set on the tokenizer/processor so ``save_pretrained`` writes ``chat_template.jinja``.
    Contract (tested): ``render(prompt_messages, add_generation_prompt=True)`` is an exact prefix of
    ``render(prompt_messages + [assistant], add_generation_prompt=False)``.
    """

    name: ClassVar[str]
    jinja: ClassVar[str]
    image_placeholder: ClassVar[str]

    def render(self, messages: list[dict], *, add_generation_prompt: bool) -> str:
        from llavida_core.chat_render import render

        return render(self.jinja, messages=messages, add_generation_prompt=add_generation_prompt)
