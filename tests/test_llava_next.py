"""The llava_next backbone: LLaMA-3 tokenizer + chat format, pooled visual prefix (§3.3), loading, inspection.

The generic behaviour (forward/backward, optimizer step, sampling, ...) is covered for every backbone by
the conformance suite; these tests cover what is specific to LLaVA-NeXT.
"""

import json

import numpy as np
import pytest
import torch
from PIL import Image

from llavida_core.answer import (
    SPAN_META,
    SPAN_OTHER,
    SPAN_PROMPT,
    SPAN_REASONING,
    SPAN_TRAJECTORY,
    format_answer,
)
from llavida_core.backbones.encoding import check_prefix_stable, model_inputs
from llavida_core.errors import UserError
from llavida_core.tiler import IDENTITY_TILER
from llavida_plugins.llava_next import LlavaNextBackbone
from llavida_plugins.llava_next.template import Llama3Template


@pytest.fixture(scope="module")
def backbone():
    return LlavaNextBackbone()


@pytest.fixture(scope="module")
def loaded(backbone):
    return backbone.preset("test", seed=0)


def _images(sizes, seed=0):
    rng = np.random.default_rng(seed)
    return [Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)) for h, w in sizes]


def _messages(n_images, text="Plan the next 3 seconds."):
    content = [{"type": "image", "view": f"CAM_{i}"} for i in range(n_images)] + [{"type": "text", "text": text}]
    return [{"role": "system", "content": [{"type": "text", "text": "You are a driver."}]},
            {"role": "user", "content": content}]


ANSWER = format_answer([[0.1, 1.0], [0.2, 2.0], [0.3, 3.0], [0.4, 4.0], [0.5, 5.0], [0.6, 6.0]],
                       [("STRAIGHT", "MAINTAIN"), ("VEER_LEFT", "DECELERATE"), ("STRAIGHT", "ACCELERATE")],
                       prediction="car at (1.00, 12.00) moves to (1.00, 15.00)", reasoning="The road is clear.")


# ---------------------------------------------------------------- chat format and tokenizer
def test_chat_template_is_llama3_header_format_and_prefix_stable(loaded):
    msgs = [{"role": "user", "content": [{"type": "text", "text": "Hi"}, {"type": "image"}]}]
    prompt = Llama3Template().render(msgs, add_generation_prompt=True)
    assert prompt == ("<|begin_of_text|><|start_header_id|>user<|end_header_id|>\n\n<image>\nHi<|eot_id|>"
                      "<|start_header_id|>assistant<|end_header_id|>\n\n")
    full = Llama3Template().render(msgs + [{"role": "assistant", "content": [{"type": "text", "text": ANSWER}]}],
                                   add_generation_prompt=False)
    assert full == prompt + ANSWER + "<|eot_id|>"
    # The processor renders the same text (the template is set on tokenizer and processor).
    for owner in (loaded.processor, loaded.tokenizer):
        assert owner.apply_chat_template(msgs, tokenize=False, add_generation_prompt=True) == prompt


def test_tokenizer_carries_llama3_special_tokens(loaded):
    tok = loaded.tokenizer
    for t in ("<|begin_of_text|>", "<|end_of_text|>", "<|start_header_id|>", "<|end_header_id|>", "<|eot_id|>",
              "<image>", "<pad>"):
        ids = tok(t, add_special_tokens=False)["input_ids"]
        assert len(ids) == 1 and tok.convert_ids_to_tokens(ids[0]) == t
    assert tok.image_token == "<image>" and tok.image_token_id == loaded.model.config.image_token_index
    assert tok.eos_token == "<|eot_id|>" and tok.pad_token == "<pad>"
    assert tok("(1.25, -3.50)")["input_ids"][0] == tok.bos_token_id  # LLaMA-3 prepends BOS
    text = "### 3-second trajectory: [(0.12, 4.50), (-0.30, 9.01)]"
    assert tok.decode(tok(text, add_special_tokens=False)["input_ids"]) == text  # byte-level: lossless


def test_tokenizer_is_deterministic(backbone):
    a, b = backbone.build_tokenizer("test"), backbone.build_tokenizer("test")
    assert a.get_vocab() == b.get_vocab()
    text = "BRAKE_TO_STOP at (12.34, -5.67)"
    assert a(text)["input_ids"] == b(text)["input_ids"]


# ---------------------------------------------------------------- pooled visual prefix
def _manual_image_features(model, pixel_values, image_size_hw):
    """Vision tower → layer -2 (drop CLS) → projector → 2x2 mean → stitch tiles → unpad → newline, by hand."""
    cfg = model.config
    side = cfg.vision_config.image_size // cfg.vision_config.patch_size
    hidden = model.model.vision_tower(pixel_values, output_hidden_states=True).hidden_states[-2][:, 1:]
    feats = model.model.multi_modal_projector(hidden)  # (5 views, side*side, D)
    views, _, dim = feats.shape
    grid = feats.reshape(views, side, side, dim)
    g = side // 2
    pooled = torch.stack([torch.stack([grid[:, 2 * i:2 * i + 2, 2 * j:2 * j + 2].mean(dim=(1, 2))
                                       for j in range(g)], dim=1) for i in range(g)], dim=1)  # (views, g, g, D)
    base = pooled[0].reshape(g * g, dim)
    tiles = pooled[1:]  # row-major 2x2 tiles
    big = torch.cat([torch.cat([tiles[0], tiles[1]], dim=1), torch.cat([tiles[2], tiles[3]], dim=1)], dim=0)
    h, w = image_size_hw
    n = 2 * g
    if w / h > 1:  # wide image: letterbox rows at top and bottom
        keep = int(round(h * n / w, 7))
        pad = (n - keep) // 2
        big = big[pad:n - pad]
    elif w / h < 1:
        keep = int(round(w * n / h, 7))
        pad = (n - keep) // 2
        big = big[:, pad:n - pad]
    rows = [torch.cat([big[r], model.model.image_newline[None]], dim=0) for r in range(big.shape[0])]
    return torch.cat([base] + rows, dim=0)


def test_pooled_forward_matches_manual_computation(loaded):
    model, processor = loaded.model, loaded.processor
    sizes = [(90, 160), (160, 90), (64, 64)]
    batch = processor(images=_images(sizes), text=["<image><image><image>"], return_tensors="pt")
    with torch.no_grad():
        got = model.model.get_image_features(batch["pixel_values"], batch["image_sizes"]).pooler_output
        for i, hw in enumerate(sizes):
            want = _manual_image_features(model, batch["pixel_values"][i], hw)
            assert got[i].shape == want.shape
            torch.testing.assert_close(got[i], want, rtol=1e-5, atol=1e-6)
            assert got[i].shape[0] == processor.image_token_count(*hw)
    # Text placeholders == features, and the stock check accepts them in a full forward.
    assert int((batch["input_ids"] == processor.image_token_id).sum()) == sum(f.shape[0] for f in got)
    with torch.no_grad():
        model(**batch)


@pytest.mark.parametrize("hw", [(900, 1600), (1600, 900), (333, 517), (37, 211), (56, 56)])
def test_placeholder_count_matches_features(loaded, hw):
    batch = loaded.processor(images=_images([hw]), text=["<image>"], return_tensors="pt")
    with torch.no_grad():
        feats = loaded.model.model.get_image_features(batch["pixel_values"], batch["image_sizes"]).pooler_output
    assert feats[0].shape[0] == int((batch["input_ids"] == loaded.processor.image_token_id).sum())
    assert batch["pixel_values"].shape[1] == 5  # 2x2 tiles + the base view, whatever the aspect ratio


def test_mismatched_image_tokens_raise(loaded):
    batch = loaded.processor(images=_images([(90, 160)]), text=["<image> go"], return_tensors="pt")
    ids = batch["input_ids"].clone()
    ids[0, (ids[0] == loaded.processor.image_token_id).nonzero()[0]] = loaded.tokenizer.pad_token_id
    with pytest.raises(ValueError, match="Image features and image tokens do not match"):
        loaded.model(input_ids=ids, pixel_values=batch["pixel_values"], image_sizes=batch["image_sizes"])


# ---------------------------------------------------------------- encoding with spans
def test_encode_spans_and_prefix_stability(loaded):
    msgs, images = _messages(6), _images([(90, 160)] * 6)
    enc = loaded.encode(msgs, images, ANSWER)
    ids, spans, labels = enc.inputs["input_ids"][0], enc.span_ids[0], enc.labels[0]
    image_pos = ids == loaded.processor.image_token_id
    assert int(image_pos.sum()) == 6 * loaded.processor.image_token_count(90, 160)
    assert (spans[image_pos] == SPAN_PROMPT).all() and (labels[: enc.prompt_length] == -100).all()
    assert (labels[enc.prompt_length:] == ids[enc.prompt_length:]).all()
    answer_spans = spans[enc.prompt_length:].tolist()
    assert set(answer_spans) == {SPAN_OTHER, SPAN_REASONING, SPAN_META, SPAN_TRAJECTORY}
    # Decoding each span's tokens gives back the answer's parts up to white space (LLaMA-3's split makes
    # the space before a number a token of its own, SPAN_OTHER, and glues newlines to a closing "]]").
    tok = loaded.tokenizer
    answer_ids = ids[enc.prompt_length:]
    text_of = {s: "".join(tok.decode(answer_ids[spans[enc.prompt_length:] == s]).split())
               for s in (SPAN_META, SPAN_TRAJECTORY)}
    assert text_of[SPAN_META] == "".join(ANSWER.split("### Correct action:")[1].split("\n")[0].split())
    assert text_of[SPAN_TRAJECTORY] == "".join(ANSWER.split("### 3-second trajectory:")[1].split())
    assert tok.convert_ids_to_tokens(int(ids[-1])) == "<|eot_id|>" and answer_spans[-1] == SPAN_OTHER
    check_prefix_stable(loaded.processor, msgs, images, ANSWER, enc)


def test_six_view_train_step_and_generation(loaded):
    import copy

    lb = copy.deepcopy(loaded)
    msgs, images = _messages(6), _images([(90, 160)] * 6, seed=1)
    batch = lb.collate([lb.encode(msgs, images, ANSWER), lb.encode(msgs[1:], images, ANSWER)])
    lb.model.train()
    out = lb.model(**model_inputs(batch, labels=True))
    out.loss.backward()
    assert torch.isfinite(out.loss) and lb.model.model.image_newline.grad.abs().sum() > 0
    lb.model.eval()
    from llavida_core.modelio.generation import greedy_answers

    texts = greedy_answers(lb, [lb.encode(msgs, images)], 5)
    assert len(texts) == 1 and isinstance(texts[0], str)


# ---------------------------------------------------------------- module keys
def test_module_keys_cover_every_parameter(loaded, backbone):
    import re

    keys = backbone.module_keys
    parts = {name: keys.part_of(name) for name, _ in loaded.model.named_parameters()}
    assert None not in parts.values(), [n for n, p in parts.items() if p is None]
    assert {"vision", "projector", "language"} == set(parts.values())
    assert parts["model.image_newline"] == "projector" and parts["lm_head.weight"] == "language"
    lora = [n for n, _ in loaded.model.named_modules() if re.fullmatch(keys.lora_target, n)]
    assert lora and all(n.startswith("model.language_model.") for n in lora)


# ---------------------------------------------------------------- inspection
def test_inspect_real_architecture(backbone):
    info = backbone.inspect()
    assert info["name"] == "llava_next" and info["checkpoint"] == "llava-hf/llama3-llava-next-8b-hf"
    assert info["parameters"] == 8_355_276_800
    # 1600x900 under 2x2 tiles + base, every 24x24 grid pooled to 12x12: 14 rows x (24 + newline) + 144.
    assert info["vision_tokens_per_image"] == 494
    assert info["prompt_tokens_six_views"] == info["prompt_text_tokens"] + 6 * 494


def test_vendored_config_carries_the_published_token_ids(backbone):
    config = backbone.real_config()
    assert config["model_type"] == "llava_next" and config["image_token_index"] == 128256
    assert (config["text_config"]["bos_token_id"], config["text_config"]["eos_token_id"]) == (128000, 128009)
    assert (config["vision_config"]["image_size"], config["vision_config"]["patch_size"]) == (336, 14)


# ---------------------------------------------------------------- loading
def test_save_load_round_trip(loaded, backbone, tmp_path):
    from transformers import AutoModelForImageTextToText, AutoProcessor

    loaded.save(tmp_path)
    assert (tmp_path / "chat_template.jinja").read_text() == Llama3Template.jinja
    again = backbone.load(str(tmp_path))
    assert type(again.model) is type(loaded.model) and type(again.processor) is type(loaded.processor)
    msgs, images = _messages(2), _images([(90, 160), (70, 50)])
    a, b = loaded.encode(msgs, images, ANSWER), again.encode(msgs, images, ANSWER)
    assert torch.equal(a.inputs["input_ids"], b.inputs["input_ids"])
    assert torch.equal(a.inputs["pixel_values"], b.inputs["pixel_values"])
    with torch.no_grad():
        torch.testing.assert_close(loaded.model(**a.inputs).logits, again.model(**b.inputs).logits, rtol=0, atol=0)
    # Saved as a stock llava_next checkpoint: plain transformers' Auto classes give the stock classes
    # (llavida's load above gives the pooled ones back from the saved stride).
    assert type(AutoModelForImageTextToText.from_pretrained(tmp_path)).__name__ == "LlavaNextForConditionalGeneration"
    assert type(AutoProcessor.from_pretrained(tmp_path)).__name__ == "LlavaNextProcessor"


def test_load_converts_a_stock_llava_next_checkpoint(loaded, backbone, tmp_path):
    """The hub checkpoint is a plain `llava_next`: loading gives the pooled classes with the tiler's grid."""
    from transformers import LlavaNextConfig, LlavaNextForConditionalGeneration, LlavaNextProcessor

    cfg = LlavaNextConfig(**{k: v for k, v in loaded.model.config.to_dict().items()
                             if k not in ("model_type", "spatial_pool_stride")})
    cfg.image_grid_pinpoints = [[56, 112], [112, 56], [112, 112]]
    stock = LlavaNextForConditionalGeneration(cfg)
    stock.load_state_dict(loaded.model.state_dict())
    stock.save_pretrained(tmp_path)
    LlavaNextProcessor(image_processor=loaded.processor.image_processor, tokenizer=loaded.tokenizer, patch_size=14,
                       vision_feature_select_strategy="default", num_additional_image_tokens=1).save_pretrained(tmp_path)
    assert json.loads((tmp_path / "config.json").read_text())["model_type"] == "llava_next"
    got = backbone.load(str(tmp_path))
    assert got.model.config.image_grid_pinpoints == [[112, 112]] and got.model.config.spatial_pool_stride == 2
    msgs, images = _messages(1), _images([(56, 120)])
    a, b = loaded.encode(msgs, images, ANSWER), got.encode(msgs, images, ANSWER)
    assert torch.equal(a.inputs["input_ids"], b.inputs["input_ids"])
    with torch.no_grad():
        torch.testing.assert_close(loaded.model(**a.inputs).logits, got.model(**b.inputs).logits)
    # Saving writes the stock (hub) key layout, so the weights stay loadable by plain LLaVA-NeXT.
    from safetensors import safe_open

    got.save(tmp_path / "again")
    keys = [sorted(safe_open(str(d / "model.safetensors"), "pt").keys()) for d in (tmp_path, tmp_path / "again")]
    assert keys[0] == keys[1]


@pytest.mark.parametrize("source", ["/nonexistent/llava-dir", "./no-such-model", "nobody/not-a-cached-model"])
def test_load_missing_source_is_one_clear_error(backbone, source):
    with pytest.raises(UserError) as err:
        backbone.load(source)
    assert "\n" not in str(err.value) and ("not found" in str(err.value) or "could not load" in str(err.value))


def test_tiler_without_base_view_is_refused(backbone):
    with pytest.raises(UserError, match="base view"):
        backbone.preset("test", options={"tiler": IDENTITY_TILER})


def test_tiny_preset_size(backbone):
    tiny = backbone.preset("tiny")
    n = sum(p.numel() for p in tiny.model.parameters())
    assert 800_000 < n < 3_000_000  # about Qwen2.5-VL's tiny (1.0 M), the one the demo was tuned on
    assert tiny.model.config.vision_config.image_size == 56
    # tied head (the tiny preset; the 8B checkpoint and the test preset keep theirs untied), one tensor
    model = tiny.model
    assert model.get_output_embeddings().weight.data_ptr() == model.get_input_embeddings().weight.data_ptr()
    test = backbone.preset("test").model
    assert test.get_output_embeddings().weight.data_ptr() != test.get_input_embeddings().weight.data_ptr()
    # every 1-3 digit group is one token, as in LLaMA-3's vocabulary
    assert all(len(tiny.tokenizer.tokenize(f"{n:03d}")) == 1 for n in range(1000))
