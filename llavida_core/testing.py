"""The conformance kit: checks every backbone, reward and perception plugin must pass offline.

Shipped for plugin authors (as scikit-learn ships ``check_estimator``). Each backbone ``check_*`` function
takes a :class:`~llavida_core.backbone.Backbone` and a built :class:`~llavida_core.backbone.LoadedBackbone`
(its ``test`` preset; and a scratch directory where it writes), and raises AssertionError on a violation. Our
own tests run them over every registered backbone (``tests/test_backbones_conformance.py``) and over a fourth
backbone from a test package (``tests/test_backbones_fourth.py``); a third-party plugin's test is one line::

    from llavida_core.testing import run_all

    def test_my_backbone_conforms(tmp_path):
        run_all(MyBackbone(), tmp_path)

Rewards and perception providers have theirs (:func:`check_reward`, :func:`check_perception`: the declared
options, ``parse_options``, ``configure``, the scores, the objects). :func:`parametrize_with_checks` makes one
pytest item per check of each plugin (``tests/test_plugin_checks.py`` runs it over the built-in ones)::

    from llavida_core.testing import parametrize_with_checks

    @parametrize_with_checks([MyReward(), MyBackbone()])
    def test_my_plugins(plugin, check):
        check(plugin)
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import BaseModel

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
from llavida_core.perception import PerceptionProvider, check_objects
from llavida_core.prompts import CAMERA_ORDER
from llavida_core.reward import Reward, Target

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


# ---------------------------------------------------------------- rewards and perception providers
UNKNOWN_OPTION = "no_such_option_xyz"  # an option no plugin declares


def _refused(call, *needles: str) -> str:
    """The one-line UserError ``call()`` raises, which must name every one of ``needles``."""
    from llavida_core.errors import UserError

    try:
        call()
    except UserError as err:
        text = str(err)
        assert "\n" not in text, f"a UserError is one line: {text!r}"
        missing = [n for n in needles if n not in text]
        assert not missing, f"{text!r} does not name {missing}"
        return text
    raise AssertionError(f"no UserError naming {list(needles)}")


def _check_options_class(obj) -> None:
    """``obj.options``: a strict pydantic class (a typo in a config is refused) with a JSON schema (listed)."""
    options = obj.options
    assert isinstance(options, type) and issubclass(options, BaseModel), \
        f"{obj.name}: `options` must be a pydantic BaseModel class, not {options!r}"
    assert options.model_config.get("extra") == "forbid", f"{obj.name}: options need extra='forbid'"
    assert isinstance(options.model_json_schema(), dict)


def _check_parse(obj, options: dict | None) -> None:
    parsed = obj.parse_options(options or {})
    assert isinstance(parsed, obj.options), f"parse_options returned {type(parsed).__name__}"
    _refused(lambda: obj.parse_options({**(options or {}), UNKNOWN_OPTION: 1}), obj.name, UNKNOWN_OPTION)


def _check_configure(obj, base: type, options: dict | None):
    """``configure(parse_options(options))``: a new object of the kind, same name, holding the settings; the
    registered object is left as it was (it is configured again for every run). Returns the configured one."""
    before = obj.settings
    settings = obj.parse_options(options or {})
    configured = obj.configure(settings)
    assert isinstance(configured, base), f"configure returned {type(configured).__name__}, not a {base.__name__}"
    assert configured is not obj, "configure must return a copy, not the registered object"
    assert configured.name == obj.name
    assert configured.settings == settings, "a configured object holds its parsed options in `settings`"
    assert obj.settings is before, "configure changed the registered object's settings"
    return configured


def check_reward_declaration(reward: Reward) -> None:
    """A Reward with a string name, boolean ``needs_occupancy`` / ``needs_map`` and a strict options class."""
    assert isinstance(reward, Reward), f"{reward!r} is not a llavida_core.reward.Reward"
    assert isinstance(reward.name, str) and reward.name, "a reward needs a string `name`"
    assert isinstance(reward.needs_occupancy, bool) and isinstance(reward.needs_map, bool)
    _check_options_class(reward)


def check_reward_options(reward: Reward, options: dict | None = None) -> None:
    """``parse_options`` gives an instance of ``options``; an unknown option is one line naming reward and option."""
    _check_parse(reward, options)


def check_reward_configure(reward: Reward, options: dict | None = None) -> None:
    """``configure(settings)`` returns a configured copy; the registered reward is unchanged."""
    _check_configure(reward, Reward, options)


def reward_target(reward: Reward) -> Target:
    """A sample for a reward: the kit's trajectory as GT, empty occupancy of both protocols when the reward
    ``needs_occupancy``, no map (a sample without one) when it ``needs_map``."""
    from llavida_core.evaluation.metrics import PROTOCOLS

    occupancy = {p: np.zeros((6, 200, 25), dtype=np.uint8) for p in PROTOCOLS} if reward.needs_occupancy else {}
    return Target(np.asarray(TRAJECTORY, dtype=np.float64), np.ones((6, 2)), occupancy=occupancy)


def check_reward_score(reward: Reward, options: dict | None = None, target: Target | None = None) -> None:
    """Each answer (reasoned, direct, unparsable) scores a finite float or None, the same twice, and scoring
    changes neither the answer nor the target."""
    configured = reward.configure(reward.parse_options(options or {}))
    target = target if target is not None else reward_target(configured)
    kept = (target.gt_traj.copy(), target.gt_mask.copy(), {k: v.copy() for k, v in target.occupancy.items()})
    for text in (answer(), answer(direct=True), "no trajectory here"):
        parsed = parse_answer(text)
        traj = None if parsed.trajectory is None else parsed.trajectory.copy()
        value = configured.score(parsed, target)
        if value is not None:
            assert not isinstance(value, (bool, np.bool_)) and isinstance(value, (int, float, np.integer,
                                                                                   np.floating)), value
            assert np.isfinite(float(value)), f"{reward.name} scored {value} for {text[:30]!r}"
        again = configured.score(parse_answer(text), target)
        assert again == value, f"{reward.name} scored the same answer {value} then {again}"
        assert traj is None or np.array_equal(traj, parsed.trajectory), "score changed the answer's trajectory"
    assert np.array_equal(kept[0], target.gt_traj) and np.array_equal(kept[1], target.gt_mask), \
        "score changed the target's GT"
    assert all(np.array_equal(v, target.occupancy[k]) for k, v in kept[2].items()), "score changed the occupancy"


REWARD_CHECKS = (check_reward_declaration, check_reward_options, check_reward_configure, check_reward_score)


def check_reward(reward: Reward, options: dict | None = None, target: Target | None = None) -> None:
    """Every reward check on ``reward`` (``options``: those to configure it with; ``target``: a sample to score,
    by default :func:`reward_target`)."""
    for check in REWARD_CHECKS:
        check(reward, **_accepted(check, {"options": options, "target": target}))


def check_perception_declaration(provider: PerceptionProvider) -> None:
    """A PerceptionProvider with a string name, a boolean ``provides_future`` and a strict options class."""
    assert isinstance(provider, PerceptionProvider), f"{provider!r} is not a PerceptionProvider"
    assert isinstance(provider.name, str) and provider.name, "a perception provider needs a string `name`"
    assert isinstance(provider.provides_future, bool)
    _check_options_class(provider)


def check_perception_options(provider: PerceptionProvider, options: dict | None = None) -> None:
    """``parse_options`` gives an instance of ``options``; an unknown option is one line naming both."""
    _check_parse(provider, options)


def check_perception_configure(provider: PerceptionProvider, options: dict | None = None) -> None:
    """``configure(settings)`` returns a configured copy; the registered provider is unchanged."""
    _check_configure(provider, PerceptionProvider, options)


def check_perception_source(provider: PerceptionProvider) -> None:
    """``with_source(path)`` (``--perception NAME:PATH``) is a configured copy of the same name reading it, or,
    for a provider that takes no source, a one-line UserError naming the provider (reading waits for
    ``objects``: the path need not exist yet)."""
    from llavida_core.errors import UserError

    before = provider.settings
    try:
        sourced = provider.with_source("no_such_dir/source.json")
    except UserError as err:
        assert "\n" not in str(err) and provider.name in str(err), f"not one line naming the provider: {err}"
        return
    assert isinstance(sourced, PerceptionProvider) and sourced is not provider and sourced.name == provider.name
    assert provider.settings is before, "with_source changed the registered provider's settings"


def _resolved(value):
    return value() if callable(value) else value


def check_perception_objects(provider: PerceptionProvider, sample, options: dict | None = None,
                             source=None) -> None:
    """On real keyframes: ``sample`` is ``(context, sample_tokens)`` or a function returning it (built when the
    check runs), ``source`` a path or a function returning one. The objects pass
    :func:`~llavida_core.perception.check_objects`, carry a future exactly when ``provides_future``, are the
    same from a second call and from a fresh copy; ``source`` and ``describe()`` are what metadata can hold."""
    import json

    context, tokens = _resolved(sample)
    source = _resolved(source)

    def configured():
        p = provider.with_source(str(source)) if source else provider
        return p.configure(p.parse_options(options or {}))

    p, fresh = configured(), configured()
    seen = 0
    for token in tokens:
        objs = check_objects(p.objects(context, token), f"perception {p.name!r}: sample {token}")
        seen += len(objs)
        futures = {o.future_bev is not None and o.future_mask is not None for o in objs}
        assert futures <= {p.provides_future}, f"{p.name}: objects with a future must match provides_future"
        for other in (p.objects(context, token), fresh.objects(context, token)):
            same = [o.track_id for o in other] == [o.track_id for o in objs] and all(
                np.array_equal(a.position_bev, b.position_bev) for a, b in zip(objs, other))
            assert same, f"{p.name}: sample {token} gave other objects the second time"
    assert seen, "the sample's keyframes gave no objects: nothing was checked"
    assert p.source is None or isinstance(p.source, str)
    details = p.describe()
    assert details is None or isinstance(details, dict)
    json.dumps(details)


PERCEPTION_CHECKS = (check_perception_declaration, check_perception_options, check_perception_configure,
                     check_perception_source)


def check_perception(provider: PerceptionProvider, sample=None, options: dict | None = None, source=None) -> None:
    """Every perception check on ``provider``; those on objects only with a ``sample`` (see
    :func:`check_perception_objects`)."""
    given = {"sample": sample, "options": options, "source": source}
    for check in PERCEPTION_CHECKS + ((check_perception_objects,) if sample is not None else ()):
        check(provider, **_accepted(check, given))


# ---------------------------------------------------------------- one pytest item per check
def _accepted(check, kwargs: dict) -> dict:
    """The ``kwargs`` ``check`` takes (the checks of a kind take different subsets)."""
    import inspect

    names = set(inspect.signature(check).parameters)
    return {k: v for k, v in kwargs.items() if k in names}


@dataclass(frozen=True)
class Check:
    """One check bound to its arguments: ``check(plugin)`` runs it, ``name`` is its part of the test id."""

    name: str
    func: Callable
    kwargs: dict = field(default_factory=dict)

    def __call__(self, plugin) -> None:
        self.func(plugin, **self.kwargs)


def _bound(checks, kwargs: dict) -> list[Check]:
    used = {k for check in checks for k in _accepted(check, kwargs)}
    unknown = sorted(set(kwargs) - used)
    if unknown:
        raise TypeError(f"no check takes {', '.join(unknown)}")
    return [Check(c.__name__, c, _accepted(c, kwargs)) for c in checks]


def _backbone_checks(backbone: Backbone) -> list[Check]:
    """The backbone checks on one ``test`` preset, built by the first check that runs and shared."""
    import tempfile

    built: list[LoadedBackbone] = []

    def loaded() -> LoadedBackbone:
        if not built:
            built.append(backbone.preset("test"))
        return built[0]

    def simple(b, check, args=()):
        check(b, loaded(), *args)

    def directory(b, check):
        with tempfile.TemporaryDirectory() as tmp:
            check(b, loaded(), Path(tmp))

    out = [Check(f"{check_forward_backward.__name__}(n_images={n})", simple,
                 {"check": check_forward_backward, "args": (n,)}) for n in (1, 6)]
    out += [Check(c.__name__, simple, {"check": c}) for c in SIMPLE_CHECKS[1:]]
    return out + [Check(c.__name__, directory, {"check": c}) for c in DIRECTORY_CHECKS]


def checks(plugin, **kwargs) -> list[Check]:
    """The checks of ``plugin``'s kind (a Backbone, a Reward or a PerceptionProvider), each bound to ``kwargs``
    (reward: ``options``, ``target``; perception: ``options``, ``source``, ``sample``, which adds the checks on
    objects)."""
    if isinstance(plugin, Backbone):
        if kwargs:
            raise TypeError(f"no backbone check takes {', '.join(sorted(kwargs))}")
        return _backbone_checks(plugin)
    if isinstance(plugin, Reward):
        return _bound(REWARD_CHECKS, kwargs)
    if isinstance(plugin, PerceptionProvider):
        data = (check_perception_objects,) if "sample" in kwargs else ()
        return _bound(PERCEPTION_CHECKS + data, kwargs)
    raise TypeError(f"no checks for {type(plugin).__name__}: give a Backbone, a Reward or a PerceptionProvider")


def parametrize_with_checks(plugins):
    """A ``pytest.mark.parametrize`` over ``(plugin, check)``, one test item per check of each plugin, with ids
    ``NAME-CHECK`` (scikit-learn's ``parametrize_with_checks``). An entry is a plugin object or
    ``(plugin, kwargs)`` for :func:`checks`::

        @parametrize_with_checks([MyReward(), (MyDetector(), {"sample": my_sample})])
        def test_my_plugins(plugin, check):
            check(plugin)
    """
    import pytest

    pairs, ids = [], []
    for entry in plugins:
        plugin, kwargs = entry if isinstance(entry, tuple) else (entry, {})
        for check in checks(plugin, **kwargs):
            pairs.append((plugin, check))
            ids.append(f"{plugin.name}-{check.name}")
    return pytest.mark.parametrize("plugin, check", pairs, ids=ids)
