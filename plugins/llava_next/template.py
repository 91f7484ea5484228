"""LLaMA-3 header chat format, as ``llava-hf/llama3-llava-next-8b-hf`` renders it.

``<|begin_of_text|>`` once, then per message ``<|start_header_id|>ROLE<|end_header_id|>\\n\\n`` + content +
``<|eot_id|>``; the generation prompt is the assistant header. As in the llava-hf templates, a message's
images come first (one ``<image>\\n`` each, in order), then its text items (in order); a message whose
content is a plain string is rendered as is.
"""

from __future__ import annotations

from llavida_core.template import ChatTemplate

BOS = "<|begin_of_text|>"
EOS = "<|end_of_text|>"
START_HEADER = "<|start_header_id|>"
END_HEADER = "<|end_header_id|>"
EOT = "<|eot_id|>"
IMAGE = "<image>"
PAD = "<pad>"  # llava-hf adds a pad token to LLaMA-3's vocabulary (LLaMA-3 itself has none)
SPECIAL_TOKENS = (BOS, EOS, START_HEADER, END_HEADER, EOT)

# One line: HF renders chat templates with trim_blocks/lstrip_blocks too, so whitespace is explicit.
LLAMA3_JINJA = (
    "{% for message in messages %}"
    "{% if loop.index0 == 0 %}{{ '<|begin_of_text|>' }}{% endif %}"
    "{{ '<|start_header_id|>' + message['role'] + '<|end_header_id|>\n\n' }}"
    "{% if message['content'] is string %}{{ message['content'] }}{% else %}"
    "{% for content in message['content'] | selectattr('type', 'equalto', 'image') %}{{ '<image>\n' }}{% endfor %}"
    "{% for content in message['content'] | selectattr('type', 'equalto', 'text') %}{{ content['text'] }}{% endfor %}"
    "{% endif %}"
    "{{ '<|eot_id|>' }}"
    "{% endfor %}"
    "{% if add_generation_prompt %}{{ '<|start_header_id|>assistant<|end_header_id|>\n\n' }}{% endif %}"
)


class Llama3Template(ChatTemplate):
    name = "llava_next"
    jinja = LLAMA3_JINJA
    image_placeholder = IMAGE
