"""Qwen2.5-VL and InternVL specifics: the tiler mapped onto native resolution controls, presets, options."""

import numpy as np
import pytest
import torch
from PIL import Image

from llavida_core.backbones.encoding import check_prefix_stable, render
from llavida_core.errors import UserError
from llavida_core.plugins import load_registry


@pytest.fixture(scope="module")
def reg():
    return load_registry()


def _nuscenes_image(h=900, w=1600):
    return Image.fromarray(np.random.RandomState(0).randint(0, 256, (h, w, 3), dtype=np.uint8))


def _msgs(n=1):
    return [{"role": "user", "content": [{"type": "image"}] * n + [{"type": "text", "text": "Plan."}]}]


@pytest.mark.parametrize("tiler, tokens", [("anyres_2x2_pool2", 700), ("identity", 576)])
def test_qwen_processor_token_count_matches_inspect(reg, tiler, tokens):
    """The preset's real processor, given a nuScenes-size image, yields the count inspect computes."""
    qwen = reg.backbone("qwen25vl")
    loaded = qwen.preset("test", options=reg.backbone_options(qwen, {"tiler": tiler}))
    enc = loaded.encode(_msgs(), [_nuscenes_image()])
    image_id = loaded.tokenizer.convert_tokens_to_ids("<|image_pad|>")
    assert int((enc.inputs["input_ids"] == image_id).sum()) == tokens
    assert qwen.vision_tokens(qwen.real_config(), (900, 1600), loaded.options)["vision_tokens"] == tokens
    t, h, w = enc.inputs["image_grid_thw"][0].tolist()
    assert (t, h * 14, w * 14) == ((1, 560, 980) if tiler != "identity" else (1, 504, 896))
    assert loaded.processor.image_processor.size["longest_edge"] == {"anyres_2x2_pool2": 720, "identity": 576}[tiler] * 784


@pytest.mark.parametrize("tiler, tiles", [("anyres_2x2_pool2", 5), ("identity", 1)])
def test_internvl_processor_tiles_2x2_plus_thumbnail(reg, tiler, tiles):
    internvl = reg.backbone("internvl")
    loaded = internvl.preset("test", options=reg.backbone_options(internvl, {"tiler": tiler}))
    enc = loaded.encode(_msgs(), [_nuscenes_image()])
    assert enc.inputs["pixel_values"].shape[0] == tiles  # 2x2 grid + the whole image as thumbnail
    per_tile = loaded.processor.image_seq_length
    ids = enc.inputs["input_ids"][0]
    ctx = loaded.tokenizer.convert_tokens_to_ids("<IMG_CONTEXT>")
    assert int((ids == ctx).sum()) == tiles * per_tile
    config = loaded.model.config.to_dict()
    assert internvl.vision_tokens(config, (900, 1600), loaded.options) == {
        "vision_tokens": tiles * per_tile, "placeholder_tokens": tiles * per_tile + 2}
    # The features of every tile reach the LM: forward works and the count check passes.
    with torch.no_grad():
        assert torch.isfinite(loaded.model(**enc.inputs).logits).all()


@pytest.mark.parametrize("name", ["qwen25vl", "internvl"])
def test_presets_sizes_and_generation(reg, name):
    backbone = reg.backbone(name)
    test, tiny = backbone.preset("test"), backbone.preset("tiny")
    n_test = sum(p.numel() for p in test.model.parameters())
    n_tiny = sum(p.numel() for p in tiny.model.parameters())
    assert 200_000 < n_test < 500_000 and 1_000_000 < n_tiny < 10_000_000, (n_test, n_tiny)
    assert len(tiny.tokenizer) > len(test.tokenizer)
    images = [Image.fromarray(np.full((56, 84, 3), 128, np.uint8))]
    from llavida_core.modelio.generation import greedy_answers

    texts = greedy_answers(test, [test.encode(_msgs(), images)], 5)
    assert len(texts) == 1 and isinstance(texts[0], str)
    # The caller's RNG is untouched by the seeded weight init.
    torch.manual_seed(123)
    want = torch.rand(1)
    torch.manual_seed(123)
    backbone.preset("test", seed=7)
    assert torch.equal(torch.rand(1), want)


@pytest.mark.parametrize("name, specials", [
    ("qwen25vl", ["<|im_start|>", "<|im_end|>", "<|endoftext|>", "<|vision_start|>", "<|vision_end|>",
                  "<|image_pad|>", "<|video_pad|>"]),
    ("internvl", ["<|im_start|>", "<|im_end|>", "<|endoftext|>", "<img>", "</img>", "<IMG_CONTEXT>", "<video>"]),
])
def test_real_special_tokens_and_chat_format(reg, name, specials, tmp_path):
    loaded = reg.backbone(name).preset("test")
    tok = loaded.tokenizer
    for token in specials:
        assert len(tok(token, add_special_tokens=False)["input_ids"]) == 1, token
    assert tok.eos_token == "<|im_end|>" and tok.pad_token == "<|endoftext|>"
    if name == "internvl":
        assert (tok.start_image_token, tok.end_image_token, tok.context_image_token, tok.video_token) == \
            ("<img>", "</img>", "<IMG_CONTEXT>", "<video>")
    else:
        assert tok.image_token == "<|image_pad|>" and loaded.processor.image_token == "<|image_pad|>"
    prompt = render(loaded.processor, _msgs(2), add_generation_prompt=True)
    assert prompt.endswith("<|im_start|>assistant\n") and prompt.startswith("<|im_start|>")
    if name == "qwen25vl":
        assert prompt.startswith("<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n")
        assert prompt.count("<|vision_start|><|image_pad|><|vision_end|>") == 2
    else:
        assert prompt.count("<IMG_CONTEXT>\n") == 2
    # llavida's own renderer (ChatTemplate.render) agrees with the processor's.
    template = reg.template(name)
    assert template.render(_msgs(2), add_generation_prompt=True) == prompt
    tok.save_pretrained(tmp_path)
    assert (tmp_path / "chat_template.jinja").read_text() == template.jinja


@pytest.mark.parametrize("name", ["qwen25vl", "internvl"])
def test_prefix_stable_with_a_system_message(reg, name):
    loaded = reg.backbone(name).preset("test")
    msgs = [{"role": "system", "content": [{"type": "text", "text": "You drive."}]}] + _msgs(1)
    images = [Image.fromarray(np.zeros((56, 56, 3), np.uint8))]
    answer = "### Correct action: [['STRAIGHT', 'MAINTAIN']]\n\n### 3-second trajectory: [(0.00, 1.00)]"
    enc = loaded.encode(msgs, images, answer)
    check_prefix_stable(loaded.processor, msgs, images, answer, enc)
    assert enc.meta["end_of_turn"] == "<|im_end|>\n"


def test_options_are_validated(reg):
    qwen = reg.backbone("qwen25vl")
    with pytest.raises(UserError, match=r"^backbone qwen25vl has no option 'colour' \(known: dtype, "):
        qwen.preset("test", options={"colour": "red"})
    with pytest.raises(UserError, match="unknown tiler 'tiles9'"):
        reg.backbone_options(qwen, {"tiler": "tiles9"})
    with pytest.raises(UserError, match="'identity' is a name; .*Registry.backbone_options"):
        qwen.preset("test", options={"tiler": "identity"})  # a name is looked up in the registry only
    with pytest.raises(UserError, match="unknown preset 'huge'.*known: test, tiny"):
        qwen.preset("huge")
    assert qwen.options().trust_remote_code is False
    assert reg.backbone("internvl").options().trust_remote_code is False


def test_load_refuses_another_backbones_checkpoint(reg, tmp_path):
    reg.backbone("qwen25vl").preset("test").save(tmp_path)
    with pytest.raises(UserError, match="model_type 'qwen2_5_vl' is not a checkpoint of backbone internvl"):
        reg.backbone("internvl").load(str(tmp_path))
    with pytest.raises(UserError, match="option dtype"):
        reg.backbone("qwen25vl").load(str(tmp_path), {"dtype": "float77"})
    loaded = reg.backbone("qwen25vl").load(str(tmp_path), {"dtype": "bfloat16"})
    assert next(loaded.model.parameters()).dtype == torch.bfloat16
