"""The Trainer subclasses and arguments of training/trainers.py, on a tiny text-only causal LM (no backbone
needed)."""

import copy

import pytest
import torch

from llavida_core.backbone import ModuleKeys
from llavida_core.config import SFTConfig, TPOConfig
from llavida_core.training.loss import dpo_loss, sequence_logps, span_weights, weighted_loss
from llavida_core.training.trainers import (
    PairwiseDPOTrainer,
    WeightedSFTTrainer,
    grad_accum_steps,
    parameter_groups,
    training_arguments,
)

KEYS = ModuleKeys(vision=("model.layers.0.mlp",), projector=("model.norm",), language=("model.", "lm_head"))


def tiny_lm(seed=0):
    from transformers import Qwen2Config, Qwen2ForCausalLM

    cfg = Qwen2Config(vocab_size=40, hidden_size=16, intermediate_size=32, num_hidden_layers=1,
                      num_attention_heads=2, num_key_value_heads=1, max_position_embeddings=64)
    torch.manual_seed(seed)
    return Qwen2ForCausalLM(cfg)


def batch(seed, b=1, t=10):
    g = torch.Generator().manual_seed(seed)
    ids = torch.randint(1, 40, (b, t), generator=g)
    spans = torch.randint(1, 5, (b, t), generator=g)
    cut = int(torch.randint(2, 6, (1,), generator=g))
    spans[:, :cut] = 0
    labels = ids.clone()
    labels[spans == 0] = -100
    return {"input_ids": ids, "attention_mask": torch.ones_like(ids), "labels": labels, "span_ids": spans,
            "loss_weights": span_weights(spans, labels, 1.2)}


def _trainer(tmp_path, model, cls=WeightedSFTTrainer, **cfg):
    kind = TPOConfig if cls is PairwiseDPOTrainer else SFTConfig
    conf = kind(**{"per_device_batch": 1, "global_batch": 2, "max_steps": 1, "lr_llm": 1e-3, "lr_vision": 1e-4,
                   **cfg})
    args = training_arguments(conf, tmp_path / "out", seed=0, disable_tqdm=True)
    return cls(model=model, args=args, module_keys=KEYS)


def test_accumulated_gradient_equals_one_big_batch(tmp_path):
    """Two micro-batches through the real Trainer.training_step == the gradient of the big-batch loss."""
    model = tiny_lm()
    ref = copy.deepcopy(model)
    trainer = _trainer(tmp_path, model)
    assert trainer.args.gradient_accumulation_steps == 2
    micro = [batch(1), batch(2)]
    samples, total = trainer.get_batch_samples(iter(micro), 2, torch.device("cpu"))
    assert float(total) == pytest.approx(sum(float(m["loss_weights"][:, 1:].sum()) for m in micro))
    model.zero_grad()
    for m in samples:
        trainer.training_step(model, dict(m), total)
    big = {k: torch.cat([m[k] for m in micro]) for k in micro[0]}
    out = ref(input_ids=big["input_ids"], attention_mask=big["attention_mask"])
    weighted_loss(out.logits, big["labels"], big["loss_weights"]).backward()
    for (name, p), (_, q) in zip(model.named_parameters(), ref.named_parameters()):
        assert torch.allclose(p.grad, q.grad, atol=1e-6, rtol=1e-4), name


def test_training_arguments_cpu_defaults(tmp_path):
    args = training_arguments(SFTConfig(), tmp_path, seed=3)
    assert args.bf16 is False and args.activation_checkpointing is False
    assert args.use_cpu == (not torch.cuda.is_available())
    assert args.gradient_accumulation_steps == 4  # paper: 1 per device x 4 GPUs, here 1 process
    with pytest.raises(Exception, match="multiple"):
        grad_accum_steps(4, 3, 1)
    assert grad_accum_steps(4, 1, 4) == 1


def test_the_arguments_carry_each_stages_settings(tmp_path):
    from llavida_core.config import GRPOConfig

    sft = training_arguments(SFTConfig(lr_llm=1e-3, lr_vision=1e-5, lr_projector=2e-4), tmp_path, seed=0)
    assert (sft.learning_rate, sft.lr_vision, sft.lr_projector) == (1e-3, 1e-5, 2e-4)
    tpo = training_arguments(TPOConfig(beta=0.3, rpo_alpha=1.0), tmp_path, seed=0)
    assert (type(tpo).__name__, tpo.beta, tpo.rpo_alpha) == ("TPOArguments", 0.3, 1.0)
    grpo = training_arguments(GRPOConfig(beta=0.0, clip_eps=0.1, iterations=2), tmp_path, seed=0)
    assert (type(grpo).__name__, grpo.beta, grpo.clip_eps, grpo.iterations) == ("GRPOArguments", 0.0, 0.1, 2)
    # the optimizer's groups come from the arguments: no attribute set after construction
    trainer = WeightedSFTTrainer(model=tiny_lm(), args=sft, module_keys=KEYS)
    lrs = {g["name"]: g["lr"] for g in trainer.create_optimizer().param_groups}
    assert lrs == {"vision": 1e-5, "projector": 2e-4, "language": 1e-3}


# What each stage's arguments take from its config (the demo profile's values, as the arguments had them before
# the one schema: beta / rpo_alpha / clip_eps / iterations were passed by name, λ went to the collator).
DEMO_STAGE_VALUES = {
    "sft": ("SFTArguments", {"lr_vision": 2e-3, "lr_projector": 2e-3, "lambda_weight": 1.2}),
    "tpo": ("TPOArguments", {"lr_vision": 0.0, "lr_projector": 3e-5, "beta": 0.1, "rpo_alpha": 1.0}),
    "grpo": ("GRPOArguments", {"lr_vision": 0.0, "lr_projector": 3e-5, "beta": 0.04, "clip_eps": 0.2,
                               "iterations": 1}),
}
# A changed value per stage field (valid for the demo config: grpo.save_steps 12 is a multiple of 3).
CHANGED = {"lr_vision": 1e-6, "lr_projector": 1e-6, "lambda_weight": 2.5, "beta": 0.5, "rpo_alpha": 0.25,
           "clip_eps": 0.1, "iterations": 3}


def _demo():
    from llavida_core.config import resolve

    return resolve(profile="demo")


@pytest.mark.parametrize("stage", sorted(DEMO_STAGE_VALUES))
def test_each_stage_arguments_take_the_configs_values(tmp_path, stage):
    from dataclasses import fields

    from llavida_core.training.trainers import stage_fields

    cfg = getattr(_demo(), stage)
    args = training_arguments(cfg, tmp_path, seed=0)
    name, expected = DEMO_STAGE_VALUES[stage]
    assert type(args).__name__ == name and stage_fields(type(args)) == list(expected)
    assert {f: getattr(args, f) for f in expected} == expected == {f: getattr(cfg, f) for f in expected}
    # no competing default: the dataclass leaves every stage field to the config
    assert all(f.default is None for f in fields(type(args)) if f.name in expected)


@pytest.mark.parametrize("stage,field", [(s, f) for s in sorted(DEMO_STAGE_VALUES) for f in DEMO_STAGE_VALUES[s][1]])
def test_a_changed_config_value_changes_the_argument(tmp_path, stage, field):
    cfg = getattr(_demo(), stage)
    assert getattr(cfg, field) != CHANGED[field]
    changed = type(cfg).model_validate({**cfg.model_dump(), field: CHANGED[field]})
    assert getattr(training_arguments(changed, tmp_path, seed=0), field) == CHANGED[field]


def test_the_sft_collator_weights_by_the_arguments_lambda(tmp_path):
    from llavida_core.training.data import SFTCollator

    class Loaded:
        def collate(self, items, padding_side):
            return {k: torch.cat([it[k] for it in items]) for k in ("input_ids", "labels", "span_ids")}

    item = batch(3)
    args = training_arguments(SFTConfig(lambda_weight=2.5), tmp_path, seed=0)
    out = SFTCollator(Loaded(), args)([item])
    assert torch.equal(out["loss_weights"], span_weights(item["span_ids"], item["labels"], 2.5))
    assert float(out["loss_weights"].max()) == 2.5


def test_a_config_that_is_no_stage_has_no_arguments(tmp_path):
    from llavida_core.config import TrainCommon

    with pytest.raises(TypeError, match="TrainCommon is not a stage config"):
        training_arguments(TrainCommon(), tmp_path, seed=0)


def test_parameter_groups_use_per_part_learning_rates():
    model = tiny_lm()
    model.model.embed_tokens.weight.requires_grad_(False)
    groups = {g["name"]: g for g in parameter_groups(model, KEYS, lr_llm=1e-3, lr_vision=1e-5, lr_projector=2e-4)}
    assert groups["vision"]["lr"] == 1e-5 and groups["projector"]["lr"] == 2e-4 and groups["language"]["lr"] == 1e-3
    ids = {id(p) for g in groups.values() for p in g["params"]}
    assert id(model.model.embed_tokens.weight) not in ids  # frozen parameters are left out
    assert id(model.lm_head.weight) in {id(p) for p in groups["language"]["params"]}


def test_dpo_trainer_loss_is_the_paper_loss(tmp_path):
    model = tiny_lm()
    trainer = _trainer(tmp_path, model, cls=PairwiseDPOTrainer, beta=0.1)
    assert type(trainer.args).__name__ == "TPOArguments" and trainer.args.rpo_alpha == 0.0
    chosen, rejected = batch(5, b=2), batch(6, b=2)
    inputs = {k: torch.cat([chosen[k], rejected[k]]) for k in ("input_ids", "attention_mask", "labels")}
    inputs["ref_logps"] = torch.tensor([[-30.0, -31.0], [-28.0, -27.5]])
    model.eval()
    got = trainer.compute_loss(model, dict(inputs))
    logps = sequence_logps(model(input_ids=inputs["input_ids"]).logits, inputs["labels"])
    want = dpo_loss(logps[:2], logps[2:], inputs["ref_logps"][:, 0], inputs["ref_logps"][:, 1], 0.1).mean()
    assert float(got.detach()) == pytest.approx(float(want.detach()), rel=1e-5)
    # the opt-in rpo_alpha adds alpha x the mean NLL per token of the chosen answers
    trainer = _trainer(tmp_path, model, cls=PairwiseDPOTrainer, beta=0.1, rpo_alpha=0.5)
    with_sft = trainer.compute_loss(model, dict(inputs))
    tokens = (inputs["labels"][:2, 1:] != -100).sum()
    nll = -logps[:2].sum() / tokens
    assert float(with_sft.detach()) == pytest.approx(float((want + 0.5 * nll).detach()), rel=1e-5)


def test_the_trainer_trains_and_saves_checkpoints(tmp_path):
    model = tiny_lm()
    conf = TPOConfig(per_device_batch=1, global_batch=1, max_steps=2, save_steps=1, save_total_limit=5,
                     lr_llm=1e-2)
    data = [batch(i) for i in range(4)]

    def collate(items):
        return {k: torch.cat([it[k] for it in items]) for k in items[0]}

    trainer = WeightedSFTTrainer(model=model, args=training_arguments(conf, tmp_path, seed=0, disable_tqdm=True),
                                 train_dataset=data, data_collator=collate, module_keys=KEYS)
    before = copy.deepcopy(model.state_dict())
    trainer.train()
    assert sorted(p.name for p in tmp_path.glob("checkpoint-*")) == ["checkpoint-1", "checkpoint-2"]
    changed = [k for k, v in model.state_dict().items() if not torch.equal(v, before[k])]
    assert changed


def test_module_part_prefers_the_longest_prefix():
    from llavida_core.training.trainers import module_part

    keys = ModuleKeys(vision=("model.visual.",), projector=("model.visual.merger.",),
                      language=("model.language_model.", "lm_head."))
    assert module_part(keys, "model.visual.blocks.0.attn.qkv.weight") == "vision"
    assert module_part(keys, "model.visual.merger.mlp.0.weight") == "projector"
    assert module_part(keys, "base_model.model.model.language_model.layers.0.q_proj.lora_A.default.weight") \
        == "language"
    assert module_part(keys, "lm_head.weight") == "language"


def test_last_checkpoint_skips_checkpoints_a_kill_cut_short(tmp_path, capsys):
    import json

    from llavida_core.modelio.saved import checkpoint_problem, last_checkpoint

    def make(step, **skip):
        d = tmp_path / f"checkpoint-{step}"
        d.mkdir()
        files = {"trainer_state.json": json.dumps({"global_step": step}), "model.safetensors": "w",
                 "optimizer.pt": "o", "scheduler.pt": "s"}
        for name, text in files.items():
            if name not in skip.get("without", ()):
                (d / name).write_text(text)
        return d

    assert last_checkpoint(tmp_path / "none") is None
    make(2)
    make(10)
    assert last_checkpoint(tmp_path) == str(tmp_path / "checkpoint-10")  # numeric, not lexical order
    (tmp_path / "checkpoint-10" / "trainer_state.json").write_text('{"global_st')
    assert last_checkpoint(tmp_path) == str(tmp_path / "checkpoint-2")
    assert "skipping incomplete checkpoint" in capsys.readouterr().err
    for i, missing in enumerate(("optimizer.pt", "scheduler.pt", "model.safetensors", "trainer_state.json")):
        assert checkpoint_problem(make(20 + i, without=(missing,))) is not None
    stale = make(7)
    (stale / "trainer_state.json").write_text(json.dumps({"global_step": 6}))
    assert "does not match" in checkpoint_problem(stale)
    assert checkpoint_problem(tmp_path / "checkpoint-2") is None


def _vlm_grads(loaded, batch, *, checkpointing: bool, args=None) -> dict:
    model = loaded.model
    if checkpointing:  # exactly as the Trainer enables it from the arguments
        model.activation_checkpointing_enable(activation_checkpointing_kwargs=dict(args.activation_checkpointing_kwargs))
    else:
        model.activation_checkpointing_disable()
    model.train()
    model.zero_grad()
    out = model(**{k: v for k, v in batch.items() if k not in ("labels", "span_ids")})
    weighted_loss(out.logits, batch["labels"], span_weights(batch["span_ids"], batch["labels"], 1.2)).backward()
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.requires_grad and p.grad is not None}


@pytest.mark.parametrize("finetune", ["full", "lora"])
def test_gradient_checkpointing_gives_the_same_gradients(tmp_path, finetune):
    """Vision tower included (full), adapters (LoRA): on/off gradients agree."""
    import llavida_core.testing as conf
    from llavida_core.plugins import load_registry
    from llavida_core.training.sft import prepare_model

    backbone = load_registry().backbone("qwen25vl")
    loaded = backbone.preset("test", options={"dtype": "float64"})
    loaded.model.double()
    cfg = SFTConfig(finetune=finetune, gradient_checkpointing=True, lora={"dropout": 0.0})
    prepare_model(loaded, backbone.module_keys, cfg)
    args = training_arguments(cfg, tmp_path, seed=0)
    assert args.activation_checkpointing is True
    batch = loaded.collate([loaded.encode(*conf.sample(2)), loaded.encode(*conf.sample(1, direct=True, seed=1))])
    off = _vlm_grads(loaded, batch, checkpointing=False)
    on = _vlm_grads(loaded, batch, checkpointing=True, args=args)
    assert off.keys() == on.keys() and off
    if finetune == "full":
        assert any(n.startswith("model.visual.blocks.") for n in on)  # the tower runs checkpointed too
    else:
        assert all("lora_" in n for n in on)
    for name in off:
        assert torch.allclose(off[name], on[name], atol=1e-10, rtol=1e-7), name


def test_gradient_checkpointing_auto_is_off_on_cpu_and_for_lora():
    from llavida_core.training.trainers import gradient_checkpointing

    assert gradient_checkpointing(SFTConfig(), cuda=True) is True
    assert gradient_checkpointing(SFTConfig(), cuda=False) is False
    assert gradient_checkpointing(SFTConfig(finetune="lora"), cuda=True) is False
    assert gradient_checkpointing(SFTConfig(gradient_checkpointing=True), cuda=False) is True
    assert gradient_checkpointing(SFTConfig(gradient_checkpointing=False), cuda=True) is False


def test_sft_trainer_logs_each_span_loss(tmp_path):
    """The logged loss_<span> values are the mean nll per token of each span (here before the one update)."""
    from llavida_core.training.loss import span_nll_means

    model = tiny_lm()
    item = batch(3, t=16)
    item["span_ids"][0, 6:] = torch.tensor([2, 2, 3, 3, 4, 4, 4, 1, 2, 4])
    item["labels"] = torch.where(item["span_ids"] == 0, -100, item["input_ids"])
    item["loss_weights"] = span_weights(item["span_ids"], item["labels"], 1.2)
    model.eval()
    with torch.no_grad():
        want = span_nll_means(model(input_ids=item["input_ids"]).logits, item["labels"], item["span_ids"])
    conf = SFTConfig(per_device_batch=1, global_batch=1, max_steps=1, logging_steps=1, lr_llm=1e-3)
    trainer = WeightedSFTTrainer(model=model, args=training_arguments(conf, tmp_path, seed=0, disable_tqdm=True),
                                 train_dataset=[item], data_collator=lambda items: items[0], module_keys=KEYS)
    trainer.train()
    logged = next(e for e in trainer.state.log_history if "loss" in e)
    assert set(want) == {"reasoning", "meta_action", "trajectory", "other"}
    for name, value in want.items():
        assert logged[f"loss_{name}"] == pytest.approx(value, rel=1e-4), name
