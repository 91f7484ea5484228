"""Chat templates are a live plugin kind: a third party's template, chosen by name in ``backbone_options``, is
the one a backbone renders with, trains on (span labels) and saves (tests/planner_template)."""

from __future__ import annotations

import planner_template
import pytest

from llavida_core import testing
from llavida_core.errors import UserError
from llavida_core.plugins import load_registry


@pytest.fixture(scope="module")
def reg():
    return load_registry(extra_plugins=[(planner_template, "planner")])


def _rendered(loaded) -> str:
    return loaded.processor.apply_chat_template(testing.messages(1), tokenize=False, add_generation_prompt=True)


def test_a_third_party_template_by_name_is_rendered_trained_on_and_saved(reg, tmp_path):
    qwen = reg.backbone("qwen25vl")
    options = reg.backbone_options(qwen, {"template": "qwen25vl_planner"})
    assert options.template is reg.template("qwen25vl_planner")
    loaded = qwen.preset("test", options=options)
    assert planner_template.SYSTEM in _rendered(loaded) and "helpful assistant" not in _rendered(loaded)
    testing.check_span_labels(qwen, loaded)  # the answer spans found through the other template
    testing.check_prefix_stable(qwen, loaded)
    testing.check_model_roundtrip(qwen, loaded, tmp_path / "saved")
    assert planner_template.SYSTEM in (tmp_path / "saved" / "model" / "chat_template.jinja").read_text()
    assert planner_template.SYSTEM in _rendered(qwen.load(str(tmp_path / "saved" / "model")))  # saved with it
    # a checkpoint's own template is replaced only when one is chosen
    stock = qwen.preset("test")
    stock.save(tmp_path / "stock")
    assert "helpful assistant" in _rendered(qwen.load(str(tmp_path / "stock")))
    assert planner_template.SYSTEM in _rendered(qwen.load(str(tmp_path / "stock"), options))


def test_a_template_must_write_the_backbones_image_placeholder(reg):
    qwen = reg.backbone("qwen25vl")
    with pytest.raises(UserError, match=r"option template: 'llava_next' writes images as '<image>'"):
        qwen.preset("test", options=reg.backbone_options(qwen, {"template": "llava_next"}))
    with pytest.raises(UserError, match=r"unknown template 'chatml2'; known: .*qwen25vl_planner"):
        reg.backbone_options(qwen, {"template": "chatml2"})
    # the backbone's own template by name needs no registry; another name does
    assert qwen.preset("test", options={"template": "qwen25vl"}).processor.chat_template == qwen.chat_template.jinja
    with pytest.raises(UserError, match="looked up through the plugin registry"):
        qwen.preset("test", options={"template": "qwen25vl_planner"})
