"""The backbone conformance suite: checks every backbone plugin must pass offline, on its ``test`` preset.

Shipped for plugin authors (as scikit-learn ships ``check_estimator``). Each ``check_*`` function takes a
:class:`~llavida_core.backbone.Backbone` and a built :class:`~llavida_core.backbone.LoadedBackbone` (and a
scratch directory where it writes), and raises AssertionError on a violation. Our own tests run them over
every registered backbone (``tests/test_backbones_conformance.py``) and over a fourth backbone from a test
package (``tests/test_backbones_fourth.py``); a third-party plugin's test is one line::

    from llavida_core.testing import run_all

    def test_my_backbone_conforms(tmp_path):
        run_all(MyBackbone(), tmp_path)
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from llavida_core.answer import (
    SPAN_META,
    SPAN_OTHER,
    SPAN_PROMPT,
    SPAN_REASONING,
    SPAN_TRAJECTORY,
    char_span_ids,
    format_actions,
    format_answer,
    format_trajectory,
    parse_answer,
)
from llavida_core.backbone import Backbone, Encoded, LoadedBackbone
from llavida_core.prompts import CAMERA_ORDER

IMAGE_SIZES = ((56, 84), (84, 112), (112, 56), (56, 56), (84, 84), (112, 112))  # (height, width), tiny on purpose
TRAJECTORY = [(0.05, 2.10), (0.12, 4.31), (0.20, 6.58), (0.31, 8.92), (0.45, 11.30), (0.62, 13.75)]
ACTIONS = [("STRAIGHT", "MAINTAIN"), ("STRAIGHT", "ACCELERATE"), ("VEER_LEFT", "DECELERATE")]
VIEWS = CAMERA_ORDER  # the dataset's camera order


# ---------------------------------------------------------------- sample data
def images(n: int, seed: int = 0) -> list:
    from PIL import Image

    rng = np.random.RandomState(seed)
    return [Image.fromarray(rng.randint(0, 256, (*IMAGE_SIZES[i % len(IMAGE_SIZES)], 3), dtype=np.uint8))
            for i in range(n)]


def messages(n_images: int, text: str = "Plan a safe 3-second trajectory.") -> list[dict]:
    content = [{"type": "image", "view": VIEWS[i % 6]} for i in range(n_images)]
    return [{"role": "user", "content": content + [{"type": "text", "text": text}]}]


def answer(direct: bool = False) -> str:
    return format_answer(TRAJECTORY, ACTIONS, prediction="car at (3.52, 12.40) moves to (3.60, 20.10)",
                         reasoning="The road ahead is clear, keep the lane and speed up gently.", direct=direct)


def sample(n_images: int, *, direct: bool = False, seed: int = 0):
    return messages(n_images), images(n_images, seed), answer(direct)


def _image_token(loaded: LoadedBackbone) -> str:
    return loaded.image_token or getattr(loaded.processor, "image_token", None)


def _image_token_id(loaded: LoadedBackbone) -> int:
    tok = loaded.tokenizer
    token = _image_token(loaded)
    assert token is not None, "a loaded backbone must expose its image placeholder token (`image_token`)"
    ids = tok.convert_tokens_to_ids([token])
    assert len(ids) == 1 and ids[0] is not None and ids[0] != tok.unk_token_id, f"{token} is not one token"
    return ids[0]


def _model_inputs(batch: dict) -> dict:
    from llavida_core.backbones.encoding import model_inputs

    return model_inputs(batch, labels=True)


def _forward(loaded: LoadedBackbone, encoded: list[Encoded], **kw):
    import torch

    batch = _model_inputs(loaded.collate(encoded, **kw))
    with torch.no_grad():
        return loaded.model(**batch)


# ---------------------------------------------------------------- checks
def check_forward_backward(backbone: Backbone, loaded: LoadedBackbone, n_images: int = 1) -> None:
    """Loss is finite and near log(vocab) at init; backward reaches the vision tower and the LM."""
    import torch

    msgs, imgs, ans = sample(n_images)
    enc = loaded.encode(msgs, imgs, ans)
    batch = _model_inputs(loaded.collate([enc]))
    loaded.model.zero_grad(set_to_none=True)
    out = loaded.model(**batch)
    assert torch.isfinite(out.loss), out.loss
    vocab = loaded.model.get_output_embeddings().weight.shape[0]
    assert 0.5 * np.log(vocab) < out.loss.item() < 2 * np.log(vocab), (out.loss.item(), vocab)
    out.loss.backward()
    keys = backbone.module_keys
    got = {part: any(p.grad is not None and p.grad.abs().sum() > 0 for n, p in loaded.model.named_parameters()
                     if keys.part_of(n) == part) for part in ("vision", "projector", "language")}
    loaded.model.zero_grad(set_to_none=True)
    assert all(got.values()), f"no gradient reached: {[k for k, v in got.items() if not v]}"
    n_tokens = int((enc.inputs["input_ids"] == _image_token_id(loaded)).sum())
    assert n_tokens >= n_images, f"{n_images} images expanded into only {n_tokens} image tokens"


def check_batch_and_padding(backbone: Backbone, loaded: LoadedBackbone) -> None:
    """Two samples of different lengths batch with right and left padding; padding changes no logits."""
    import torch

    a = loaded.encode(*sample(1))
    b = loaded.encode(*sample(2, direct=True, seed=1))
    alone = _forward(loaded, [a]).logits[0]
    for side in ("right", "left"):
        batch = loaded.collate([a, b], padding_side=side)
        n = a.inputs["input_ids"].shape[1]
        width = batch["input_ids"].shape[1]
        assert width == max(n, b.inputs["input_ids"].shape[1])
        assert batch["labels"].shape == batch["input_ids"].shape == batch["span_ids"].shape
        assert int(batch["attention_mask"][0].sum()) == n
        pad = batch["labels"][0] == -100
        assert (batch["span_ids"][0][pad] == SPAN_PROMPT).all()
        with torch.no_grad():
            logits = loaded.model(**_model_inputs(batch)).logits[0]
        rows = slice(0, n) if side == "right" else slice(width - n, width)
        torch.testing.assert_close(logits[rows], alone, atol=2e-4, rtol=1e-4)


def check_sampling(backbone: Backbone, loaded: LoadedBackbone) -> None:
    """``generate`` works greedily and with sampling from a left-padded batch of prompts."""
    import torch

    prompts = [loaded.encode(messages(1), images(1)), loaded.encode(messages(2, "Drive."), images(2, seed=3))]
    assert prompts[0].labels is None
    batch = _model_inputs(loaded.collate(prompts, padding_side="left"))
    batch.pop("labels", None)
    pad = loaded.tokenizer.pad_token_id
    with torch.no_grad():
        greedy = loaded.model.generate(**batch, max_new_tokens=6, do_sample=False, pad_token_id=pad)
        torch.manual_seed(0)
        sampled = loaded.model.generate(**batch, max_new_tokens=6, do_sample=True, top_k=50, pad_token_id=pad)
    width = batch["input_ids"].shape[1]
    assert greedy.shape[0] == 2 and width < greedy.shape[1] <= width + 6
    assert sampled.shape[0] == 2 and width < sampled.shape[1] <= width + 6
    texts = loaded.tokenizer.batch_decode(sampled[:, width:], skip_special_tokens=True)
    assert len(texts) == 2 and all(isinstance(t, str) for t in texts)


def check_image_count_mismatch(backbone: Backbone, loaded: LoadedBackbone) -> None:
    """Fewer/more images than placeholders is a clear error at encode time and at forward time."""
    import pytest

    with pytest.raises(ValueError, match=r"2 image.*1 image"):
        loaded.encode(messages(2), images(1), answer())
    with pytest.raises(ValueError, match=r"1 image.*3 image"):
        loaded.encode(messages(1), images(3), answer())
    # The model's own check: one image token less than the image's features.
    enc = loaded.encode(*sample(1))
    ids = enc.inputs["input_ids"].clone()
    image_id = _image_token_id(loaded)
    first = int((ids[0] == image_id).nonzero()[0, 0])
    ids[0, first] = loaded.tokenizer.convert_tokens_to_ids(loaded.tokenizer.tokenize("a"))[0]
    enc.inputs["input_ids"] = ids
    with pytest.raises((ValueError, RuntimeError), match=r"(?i)token|feature|match"):
        _forward(loaded, [enc])


def _encode_with(processor, loaded: LoadedBackbone, msgs, imgs, ans):
    from llavida_core.backbones.encoding import encode_conversation

    return encode_conversation(processor, msgs, imgs, ans, image_token=_image_token(loaded),
                               processor_kwargs=loaded.processor_kwargs())


def check_processor_roundtrip(backbone: Backbone, loaded: LoadedBackbone, tmp: Path) -> None:
    """save_pretrained + AutoProcessor.from_pretrained: same ids and pixels; chat_template.jinja written."""
    import torch
    from transformers import AutoProcessor

    out = Path(tmp) / "processor"
    loaded.processor.save_pretrained(out)
    assert (out / "chat_template.jinja").is_file(), "processor.save_pretrained did not write chat_template.jinja"
    again = AutoProcessor.from_pretrained(out, local_files_only=True)
    assert type(again) is type(loaded.processor)
    msgs, imgs, ans = sample(3)
    a, b = _encode_with(loaded.processor, loaded, msgs, imgs, ans), _encode_with(again, loaded, msgs, imgs, ans)
    assert set(a.inputs) == set(b.inputs)
    for key in a.inputs:
        assert torch.equal(a.inputs[key], b.inputs[key]), key
    assert torch.equal(a.span_ids, b.span_ids)
    assert again.tokenizer.chat_template == loaded.tokenizer.chat_template


def check_model_roundtrip(backbone: Backbone, loaded: LoadedBackbone, tmp: Path) -> None:
    """LoadedBackbone.save + Backbone.load: identical encodings and identical logits."""
    import torch

    out = Path(tmp) / "model"
    loaded.save(out)
    assert (out / "config.json").is_file() and (out / "chat_template.jinja").is_file()
    again = backbone.load(str(out), loaded.options)
    assert type(again.model) is type(loaded.model)
    enc_a, enc_b = loaded.encode(*sample(2)), again.encode(*sample(2))
    for key in enc_a.inputs:
        assert torch.equal(enc_a.inputs[key], enc_b.inputs[key]), key
    assert torch.equal(enc_a.span_ids, enc_b.span_ids) and torch.equal(enc_a.labels, enc_b.labels)
    torch.testing.assert_close(_forward(again, [enc_b]).logits, _forward(loaded, [enc_a]).logits, atol=0, rtol=0)


def check_optimizer_step(backbone: Backbone, loaded: LoadedBackbone) -> None:
    """Vision tower frozen by module keys: after one step every trainable tensor changed, frozen ones didn't."""
    import torch

    fresh = backbone.preset("test", seed=1)
    model = fresh.model
    model.train()
    keys = backbone.module_keys
    for name, p in model.named_parameters():
        p.requires_grad_(keys.part_of(name) != "vision")
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    batch = _model_inputs(fresh.collate([fresh.encode(*sample(2)), fresh.encode(*sample(1, direct=True))]))
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=1.0)
    model(**batch).loss.backward()
    opt.step()
    frozen = [n for n, p in model.named_parameters() if not p.requires_grad]
    trainable = [n for n, p in model.named_parameters() if p.requires_grad]
    assert frozen and trainable
    unchanged = [n for n in trainable if torch.equal(before[n], dict(model.named_parameters())[n])]
    moved = [n for n in frozen if not torch.equal(before[n], dict(model.named_parameters())[n])]
    assert not unchanged, f"trainable parameters did not change: {unchanged[:5]}"
    assert not moved, f"frozen parameters changed: {moved[:5]}"


def check_module_keys(backbone: Backbone, loaded: LoadedBackbone) -> None:
    """Every parameter falls in exactly one of vision / projector / language; the LoRA regex hits only the LM."""
    keys = backbone.module_keys
    parts: dict[str | None, list[str]] = {}
    for name, _ in loaded.model.named_parameters():
        parts.setdefault(keys.part_of(name), []).append(name)
    assert None not in parts, f"parameters outside every module key: {parts[None][:5]}"
    for part in ("vision", "projector", "language"):
        assert parts.get(part), f"module key {part!r} resolves to no parameter"
    lora = re.compile(keys.lora_target)
    targets = [n for n, _ in loaded.model.named_modules() if lora.fullmatch(n)]
    assert targets, f"LoRA target {keys.lora_target!r} matches no module"
    off = [n for n in targets if keys.part_of(n + ".weight") != "language"]
    assert not off, f"LoRA target matches modules outside the language model: {off[:3]}"


def _decoded_offsets(tokenizer, ids: list[int]) -> list[tuple[int, int]]:
    """Character offsets of each token in the concatenated decoding (independent of offset_mapping)."""
    offsets, at = [], 0
    for i in range(len(ids)):
        end = len(tokenizer.decode(ids[: i + 1], skip_special_tokens=False, clean_up_tokenization_spaces=False))
        offsets.append((at, end))
        at = end
    return offsets


def _nospace(text: str) -> str:
    return re.sub(r"\s+", "", text)


def check_span_labels(backbone: Backbone, loaded: LoadedBackbone) -> None:
    """Span ids follow docs/data-format.md "Loss spans", through image-token expansion, for both answer forms."""
    import torch

    image_id = _image_token_id(loaded)
    for direct in (False, True):
        msgs, imgs, ans = sample(3, direct=direct)
        enc = loaded.encode(msgs, imgs, ans)
        ids, spans, labels = enc.inputs["input_ids"][0], enc.span_ids[0], enc.labels[0]
        assert spans.shape == ids.shape == labels.shape
        p = enc.prompt_length
        assert (spans[:p] == SPAN_PROMPT).all() and (labels[:p] == -100).all(), "prompt tokens must weigh 0"
        assert (spans[p:] != SPAN_PROMPT).all() and torch.equal(labels[p:], ids[p:]), "answer tokens are labelled"
        assert (spans[ids == image_id] == SPAN_PROMPT).all(), "image tokens must weigh 0"
        assert int((ids[:p] == image_id).sum()) == int((ids == image_id).sum()), "image tokens after the prompt"
        tail = ids[p:].tolist()
        n_ans = len(loaded.tokenizer(ans, add_special_tokens=False)["input_ids"])
        eot = tail[n_ans:]
        assert eot, "the end-of-turn token(s) must follow the answer (the model learns to stop)"
        assert (spans[p + n_ans:] == SPAN_OTHER).all()
        assert loaded.tokenizer.decode(tail[:n_ans], skip_special_tokens=False) == ans
        # The rule, checked through decoding: a token's span is that of its first non-space character
        # (an all-space token: that of its first character, so spaces inside a waypoint list stay in it).
        chars = char_span_ids(ans)
        for (start, end), span in zip(_decoded_offsets(loaded.tokenizer, tail[:n_ans]), spans[p:p + n_ans].tolist()):
            first = next((c for c in range(start, end) if not ans[c].isspace()), start)
            assert span == int(chars[first]), (ans[start:end], span)
        # Compare without whitespace: separators between spans are SPAN_OTHER.
        text_of = {s: _nospace(loaded.tokenizer.decode([t for t, k in zip(tail, spans[p:].tolist()) if k == s]))
                   for s in (SPAN_REASONING, SPAN_META, SPAN_TRAJECTORY)}
        assert text_of[SPAN_TRAJECTORY] == _nospace(format_trajectory(TRAJECTORY))
        assert text_of[SPAN_META] == _nospace(format_actions(ACTIONS))
        np.testing.assert_allclose(parse_answer(ans).trajectory, TRAJECTORY)
        if direct:
            assert text_of[SPAN_REASONING] == ""
        else:
            assert text_of[SPAN_REASONING].startswith("<prediction>") and text_of[SPAN_REASONING].endswith("</think>")


def check_prefix_stable(backbone: Backbone, loaded: LoadedBackbone) -> None:
    """The generation prompt is a prefix of prompt + answer, and prompt ids + answer ids + end-of-turn ids
    equal the processor's encoding of the whole rendered conversation."""
    from llavida_core.backbones.encoding import check_prefix_stable

    for n, direct in ((1, False), (6, True)):
        msgs, imgs, ans = sample(n, direct=direct)
        check_prefix_stable(loaded.processor, msgs, imgs, ans, loaded.encode(msgs, imgs, ans),
                            processor_kwargs=loaded.processor_kwargs())
    # A trailing assistant message is the same as passing the answer.
    msgs, imgs, ans = sample(1)
    a = loaded.encode(msgs + [{"role": "assistant", "content": [{"type": "text", "text": ans}]}], imgs)
    b = loaded.encode(msgs, imgs, ans)
    assert a.inputs["input_ids"].tolist() == b.inputs["input_ids"].tolist()


def check_tokenizer(backbone: Backbone, loaded: LoadedBackbone) -> None:
    """The preset tokenizer: special tokens are single tokens, EOS is set, driving text round-trips."""
    tok = loaded.tokenizer
    assert tok.eos_token_id is not None and tok.pad_token_id is not None
    for token in tok.all_special_tokens:
        assert len(tok(token, add_special_tokens=False)["input_ids"]) == 1, token
    text = answer()
    assert tok.decode(tok(text, add_special_tokens=False)["input_ids"]) == text
    assert tok.chat_template and loaded.processor.chat_template == tok.chat_template
    assert len(tok) < 4096, "the test preset's vocabulary should stay small"


def check_preset_deterministic(backbone: Backbone, loaded: LoadedBackbone) -> None:
    """Same seed → same weights and vocabulary; another seed → other weights; ~0.3 M parameters."""
    import torch

    a, b, c = backbone.preset("test", seed=0), backbone.preset("test", seed=0), backbone.preset("test", seed=5)
    assert a.tokenizer.get_vocab() == b.tokenizer.get_vocab()
    sa, sb, sc = a.model.state_dict(), b.model.state_dict(), c.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert any(not torch.equal(sa[k], sc[k]) for k in sa if sa[k].is_floating_point())
    n = sum(p.numel() for p in a.model.parameters())
    assert 100_000 < n < 1_000_000, n


def check_inspect(backbone: Backbone, loaded: LoadedBackbone) -> None:
    """The real architecture on the meta device: billions of parameters and positive token counts."""
    info = backbone.inspect()
    for key in ("name", "checkpoint", "parameters", "vision_tokens_per_image", "prompt_tokens_six_views"):
        assert key in info, key
    assert info["name"] == backbone.name and info["checkpoint"] == backbone.checkpoint
    assert isinstance(info["parameters"], int) and info["parameters"] > 10 ** 8
    assert isinstance(info["vision_tokens_per_image"], int) and info["vision_tokens_per_image"] > 0
    assert info["prompt_tokens_six_views"] > 6 * info["vision_tokens_per_image"]


SIMPLE_CHECKS = (check_forward_backward, check_batch_and_padding, check_sampling, check_image_count_mismatch,
                 check_optimizer_step, check_module_keys, check_span_labels, check_prefix_stable, check_tokenizer,
                 check_preset_deterministic, check_inspect)
DIRECTORY_CHECKS = (check_processor_roundtrip, check_model_roundtrip)


def run_all(backbone: Backbone, tmp: Path, loaded: LoadedBackbone | None = None) -> None:
    """Every check, in order, on ``backbone``'s test preset."""
    loaded = loaded or backbone.preset("test")
    check_forward_backward(backbone, loaded, 1)
    check_forward_backward(backbone, loaded, 6)
    for check in SIMPLE_CHECKS[1:]:
        check(backbone, loaded)
    for check in DIRECTORY_CHECKS:
        check(backbone, loaded, Path(tmp) / check.__name__)
