"""The trainers and their arguments: the one module that touches transformers' ``Trainer`` (pinned:
transformers 5.27.1, trl 1.20.0).

Each stage's ``TrainingArguments`` subclass (:class:`SFTArguments`, :class:`TPOArguments`,
:class:`GRPOArguments`) is built from its stage config by :func:`training_arguments`; the stage's own settings
(λ, β, rpo_alpha, clip ε, μ) are the config's fields of the same name, and the trainers (the SFT collator for λ)
read them from ``args``, as trl's trainers do.

Three ``Trainer`` subclasses, overriding only public, documented extension points
(``get_batch_samples``, ``compute_loss``, ``create_optimizer``, ``loss_is_scaled_for_ga``); GRPO with μ > 1 also
overrides ``_get_train_sampler``, a private hook of transformers 5.27 that trl's own trainers override the same way:

- :class:`WeightedSFTTrainer`: the span-weighted loss of §3.3, normalised by Σw of the global batch
  (all micro-batches of an optimizer step on all processes), so gradient accumulation and DDP/FSDP/ZeRO
  give the loss of one big batch.
- :class:`OnlineGRPOTrainer`: GRPO; each micro-batch is a list of prompt indices, answered, scored and encoded
  by the stage's ``rollout`` during the step (so sampling follows the policy being trained).
- :class:`PairwiseDPOTrainer`: the TPO loss of §3.4 on pairs encoded by *our* backbone ``encode`` with
  reference log-probs computed beforehand from the explicitly loaded SFT checkpoint. We do not use
  ``trl.DPOTrainer``: it re-tokenises prompts with the processor's own path (our custom processors and
  image tilers would have to match it token for token), refuses precomputed reference log-probs for vision
  data, and rebuilds the reference from ``config._name_or_path`` when none is given.

Everything here is the Trainer's machinery: checkpoints every ``save_steps``, ``resume_from_checkpoint``,
LR schedule, progress bar, torchrun/accelerate process groups.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, fields
from typing import Any

import torch
from transformers import Trainer, TrainerCallback, TrainingArguments

from llavida_core.config import GRPOConfig, SFTConfig, TPOConfig
from llavida_core.training.loss import (
    chosen_nll,
    dpo_loss,
    grpo_loss,
    sequence_logps,
    span_nll_sums,
    token_logps,
    token_nll,
    weighted_sum,
)
from llavida_core.training.pipeline import world

_WRAPPER_PARTS = re.compile(r"(^|\.)(base_model\.model|_fsdp_wrapped_module|_checkpoint_wrapped_module|module)\.")


def bf16_supported() -> bool:
    return torch.cuda.is_available() and torch.cuda.is_bf16_supported()


def grad_accum_steps(global_batch: int, per_device_batch: int, processes: int) -> int:
    """Gradient-accumulation steps that make ``global_batch`` from ``per_device_batch`` x ``processes``."""
    per_step = per_device_batch * processes
    if global_batch % per_step:
        from llavida_core.errors import UserError

        raise UserError(f"global_batch {global_batch} is not a multiple of per_device_batch {per_device_batch}"
                        f" x {processes} processes")
    return global_batch // per_step


def _from_config(help: str):
    """A field of a stage's arguments that :func:`training_arguments` copies from the stage config's field of the
    same name. Its ``None`` only marks "set by the stage config" (a dataclass under ``TrainingArguments`` needs a
    default): the pydantic config (:mod:`llavida_core.config`) is the one place a default is stated, so the two
    schemas cannot drift."""
    return field(default=None, metadata={"help": help})


@dataclass
class LlavidaArguments(TrainingArguments):
    """``TrainingArguments`` plus what our trainers read (trl's shape: its DPOConfig / GRPOConfig are such
    subclasses): the learning rates of the vision tower and the projector beside ``learning_rate`` (the LLM's).
    Every field beyond ``TrainingArguments``' is the stage config's (:func:`_from_config`)."""

    lr_vision: float = _from_config("learning rate of the vision tower")
    lr_projector: float | None = _from_config("of the projector; None = learning_rate")


@dataclass
class SFTArguments(LlavidaArguments):
    lambda_weight: float = _from_config("λ on the meta-action and trajectory spans (read by the SFT collator)")


@dataclass
class TPOArguments(LlavidaArguments):
    beta: float = _from_config("DPO temperature β")
    rpo_alpha: float = _from_config("opt-in SFT term on y+ (trl's rpo_alpha); 0 = the paper")


@dataclass
class GRPOArguments(LlavidaArguments):
    beta: float = _from_config("KL weight to the reference")
    clip_eps: float = _from_config("ratio clip ε")
    iterations: int = _from_config("μ: optimizer steps per sampled batch")


# Each stage config's arguments, keyed by the config class (here, not on the config: config.py stays free of
# transformers and below training/).
STAGE_ARGUMENTS: dict[type, type[LlavidaArguments]] = {
    SFTConfig: SFTArguments, TPOConfig: TPOArguments, GRPOConfig: GRPOArguments}
_TRAINER_FIELDS = frozenset(f.name for f in fields(TrainingArguments))


def stage_fields(cls: type[LlavidaArguments]) -> list[str]:
    """The fields of ``cls`` that come from the stage config (all those ``TrainingArguments`` lacks)."""
    return [f.name for f in fields(cls) if f.name not in _TRAINER_FIELDS]


def arguments_class(cfg) -> type[LlavidaArguments]:
    """The arguments class of the stage config ``cfg`` (of a subclass of one: its nearest)."""
    for kind in type(cfg).__mro__:
        if kind in STAGE_ARGUMENTS:
            return STAGE_ARGUMENTS[kind]
    stages = ", ".join(c.__name__ for c in STAGE_ARGUMENTS)
    raise TypeError(f"{type(cfg).__name__} is not a stage config ({stages})")


def training_arguments(cfg, output_dir, *, seed: int, disable_tqdm: bool | None = None) -> LlavidaArguments:
    """The arguments of the stage whose config ``cfg`` is (:class:`llavida_core.config.SFTConfig`,
    ``TPOConfig``, ``GRPOConfig``): its class's :func:`stage_fields` copied from ``cfg`` by name, the
    ``TrainingArguments`` ones translated below; bf16 only where the GPU has it."""
    cls = arguments_class(cfg)
    own = {name: getattr(cfg, name) for name in stage_fields(cls)}
    cuda = torch.cuda.is_available()
    bf16 = bf16_supported() if cfg.bf16 == "auto" else bool(cfg.bf16)
    checkpointing = gradient_checkpointing(cfg, cuda=cuda)
    kwargs: dict[str, Any] = {}
    if checkpointing:
        # Non-reentrant: gradients reach LoRA adapters and a frozen tower's inputs without
        # enable_input_require_grads, and equal the unchecked ones (tests/test_training_seam.py).
        kwargs["activation_checkpointing_kwargs"] = {"use_reentrant": False}
    if cfg.max_steps is not None:
        kwargs["max_steps"] = cfg.max_steps
    return cls(
        output_dir=str(output_dir),
        per_device_train_batch_size=cfg.per_device_batch,
        gradient_accumulation_steps=grad_accum_steps(cfg.global_batch, cfg.per_device_batch, world()),
        num_train_epochs=float(cfg.epochs),
        learning_rate=cfg.lr_llm,
        lr_scheduler_type=cfg.lr_scheduler,
        warmup_steps=cfg.warmup_ratio,  # a float < 1 is a ratio of the total steps in transformers 5
        weight_decay=cfg.weight_decay,
        max_grad_norm=cfg.max_grad_norm,
        logging_steps=cfg.logging_steps,
        save_strategy="steps",
        save_steps=cfg.save_steps,
        save_total_limit=cfg.save_total_limit,
        bf16=bf16,
        activation_checkpointing=checkpointing,
        use_cpu=not cuda,
        seed=seed,
        data_seed=seed,
        report_to=list(cfg.report_to) or "none",
        remove_unused_columns=False,
        label_names=["labels"],
        dataloader_num_workers=0,
        ddp_find_unused_parameters=False,
        average_tokens_across_devices=False,  # we gather Σw ourselves (get_batch_samples)
        disable_tqdm=disable_tqdm,
        **own,
        **kwargs,
    )


def gradient_checkpointing(cfg, *, cuda: bool) -> bool:
    """``auto``: on for a full fine-tune on CUDA (an 8B VLM with six views needs it on one 80 GB GPU),
    off on CPU (steps ~15x slower for memory these models do not need) and for LoRA."""
    if cfg.gradient_checkpointing == "auto":
        return cuda and cfg.finetune == "full"
    return bool(cfg.gradient_checkpointing)


def _clean_name(name: str) -> str:
    return _WRAPPER_PARTS.sub(r"\1", name)


def module_part(module_keys, name: str) -> str:
    """:meth:`ModuleKeys.part_of <llavida_core.backbone.ModuleKeys.part_of>` (the longest matching prefix) of a
    parameter name seen through peft / FSDP / checkpointing wrappers; unmatched names are language."""
    return module_keys.part_of(_clean_name(name)) or "language"


def parameter_groups(model, module_keys, *, lr_llm: float, lr_vision: float, lr_projector: float | None,
                     weight_decay: float = 0.0) -> list[dict]:
    """Optimizer groups by module part (vision / projector / language), each with its own learning rate."""
    lrs = {"vision": lr_vision, "projector": lr_llm if lr_projector is None else lr_projector,
           "language": lr_llm}
    groups: dict[str, list] = {"vision": [], "projector": [], "language": []}
    for name, param in model.named_parameters():
        if not param.requires_grad:
            continue
        part = module_part(module_keys, name)
        groups[part].append(param)
    return [{"params": ps, "lr": lrs[part], "weight_decay": weight_decay, "name": part}
            for part, ps in groups.items() if ps]


def check_finite(loss, stage: str, step: int) -> None:
    """Stop the stage when the loss is NaN or infinite: the weights are then garbage (a NaN gradient makes
    NaN weights, so the next step's loss shows it too), and the Trainer would log 0.0 and "succeed"."""
    if not bool(torch.isfinite(loss.detach()).all()):
        from llavida_core.errors import UserError

        raise UserError(f"{stage} step {step + 1}: the loss is {float(loss.detach())} (not finite); the weights "
                        f"diverged: lower the learning rate or check the data")


def check_finite_weights(model, stage: str, step: int) -> None:
    """Stop the stage when a trainable weight is NaN or infinite after optimizer step ``step``: the loss check
    sees such an update only at the next step's forward, and the last step of a stage has none (its garbage
    weights were saved as the stage's model). One sum per tensor, accumulated in float32: no copy of the weights."""
    sums = [p.detach().sum(dtype=torch.float32) for p in model.parameters() if p.requires_grad and p.numel()]
    if sums and not bool(torch.isfinite(torch.stack([s.to(sums[0].device) for s in sums]).sum())):
        from llavida_core.errors import UserError

        raise UserError(f"{stage} step {step}: the weights are not finite after the update (a NaN or infinite "
                        f"gradient); the weights diverged: lower the learning rate or check the data")


class FiniteWeights(TrainerCallback):
    """:func:`check_finite_weights` after every optimizer step, before the step's checkpoint is written."""

    def __init__(self, stage: str):
        self.stage = stage

    def on_step_end(self, args, state, control, model=None, **kwargs):
        if model is not None:
            check_finite_weights(model, self.stage, state.global_step)


class _GroupedOptimizerMixin:
    """``create_optimizer`` with one learning rate per module part (the paper's LLM / vision rates, from
    :class:`LlavidaArguments`); ``module_keys`` (the backbone's) says which parameter is which part. Every
    optimizer step's weights are checked finite (:class:`FiniteWeights`, named by ``stage``)."""

    stage: str = "training"

    def __init__(self, *args, module_keys, **kwargs):
        super().__init__(*args, **kwargs)
        self.module_keys = module_keys
        self.add_callback(FiniteWeights(self.stage))

    def create_optimizer(self, model=None):
        if self.optimizer is None:
            opt_model = self.model if model is None else model
            groups = parameter_groups(opt_model, self.module_keys, weight_decay=self.args.weight_decay,
                                      lr_llm=self.args.learning_rate, lr_vision=self.args.lr_vision,
                                      lr_projector=self.args.lr_projector)
            self.optimizer = torch.optim.AdamW(groups, betas=(self.args.adam_beta1, self.args.adam_beta2),
                                               eps=self.args.adam_epsilon)
        return self.optimizer


class WeightedSFTTrainer(_GroupedOptimizerMixin, Trainer):
    """Σ w·nll / Σ w over the global batch. Batches carry ``labels`` and ``loss_weights`` (unshifted)."""

    stage = "SFT"

    loss_is_scaled_for_ga = True  # compute_loss divides by the Σw of the whole accumulated global batch

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._span_stats: dict = {}

    def get_batch_samples(self, epoch_iterator, num_batches, device):
        batches = []
        for _ in range(num_batches):
            try:
                batches.append(next(epoch_iterator))
            except StopIteration:
                break
        total = torch.zeros((), dtype=torch.float64)
        for batch in batches:
            total += batch["loss_weights"][:, 1:].double().sum()
        total = total.to(device)
        if self.args.world_size > 1:
            total = self.accelerator.gather(total.reshape(1)).sum()
        return batches, total.float()

    def compute_loss(self, model, inputs, return_outputs=False, num_items_in_batch=None):
        inputs = dict(inputs)
        labels = inputs.pop("labels")
        weights = inputs.pop("loss_weights")
        span_ids = inputs.pop("span_ids", None)
        outputs = model(**inputs)
        nll = token_nll(outputs.logits, labels)
        num, den = weighted_sum(outputs.logits, labels, weights, nll=nll)
        if model.training and span_ids is not None:
            for name, (total, n) in span_nll_sums(nll, labels, span_ids).items():
                acc = self._span_stats.setdefault(name, [0.0, 0])
                acc[0] += total
                acc[1] += n
        if model.training and num_items_in_batch is not None:
            # DDP/FSDP average gradients over processes; undo that so the global Σw is the only divisor.
            loss = num / num_items_in_batch.to(num.device).clamp_min(1e-12) * self.accelerator.num_processes
        else:
            loss = num / den.clamp_min(1e-12)
        if model.training:
            check_finite(loss, "SFT", self.state.global_step)
        return (loss, outputs) if return_outputs else loss

    def log(self, logs, start_time=None):
        """Adds the mean nll per answer token of each span since the last log (``loss_reasoning``,
        ``loss_meta_action``, ``loss_trajectory``, ``loss_other``) beside the weighted loss."""
        if self._span_stats and "loss" in logs:
            logs = {**logs, **{f"loss_{name}": total / max(n, 1) for name, (total, n) in self._span_stats.items()}}
            self._span_stats.clear()
        return super().log(logs, start_time)


class PairwiseDPOTrainer(_GroupedOptimizerMixin, Trainer):
    """TPO: batches hold chosen rows then rejected rows, and ``ref_logps`` (B, 2) from the reference."""

    stage = "TPO"

    loss_is_scaled_for_ga = False  # a mean over pairs; the Trainer divides by the accumulation steps

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._pair_stats: list = []

    def compute_loss(self, model, inputs, return_outputs=False, num_items_in_batch=None):
        inputs = dict(inputs)
        labels = inputs.pop("labels")
        ref = inputs.pop("ref_logps")
        inputs.pop("span_ids", None)
        inputs.pop("loss_weights", None)
        outputs = model(**inputs)
        logps = sequence_logps(outputs.logits, labels)
        n = ref.shape[0]
        ref = ref.to(logps.device, logps.dtype)
        losses = dpo_loss(logps[:n], logps[n:], ref[:, 0], ref[:, 1], self.args.beta)
        loss = losses.mean()
        if self.args.rpo_alpha:
            loss = loss + self.args.rpo_alpha * chosen_nll(logps[:n], labels[:n])
        if model.training:
            check_finite(loss, "TPO", self.state.global_step)
            margin = ((logps[:n] - logps[n:]) - (ref[:, 0] - ref[:, 1])).detach()
            self._pair_stats.append((float((margin > 0).float().mean()), float(margin.mean())))
        return (loss, outputs) if return_outputs else loss

    def log(self, logs, start_time=None):
        if self._pair_stats and "loss" in logs:
            acc, margin = zip(*self._pair_stats)
            logs = {**logs, "reward_accuracy": sum(acc) / len(acc), "margin": sum(margin) / len(margin)}
            self._pair_stats.clear()
        return super().log(logs, start_time)


class RepeatChunks(torch.utils.data.Sampler):
    """Prompt indices in a seeded order per epoch, each chunk of ``chunk`` (one optimizer step's prompts)
    yielded ``repeats`` times in a row: GRPO's μ steps on one sampled batch see the same prompts (trl's
    RepeatSampler idea)."""

    def __init__(self, n: int, chunk: int, repeats: int, seed: int):
        self.n, self.chunk, self.repeats, self.seed, self.epoch = n, chunk, repeats, seed, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.n * self.repeats

    def __iter__(self):
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        order = torch.randperm(self.n, generator=g).tolist()
        for start in range(0, self.n, self.chunk):
            for _ in range(self.repeats):
                yield from order[start:start + self.chunk]


class OnlineGRPOTrainer(_GroupedOptimizerMixin, Trainer):
    """GRPO. Batches hold ``index`` (prompt indices); ``rollout(indices, step)`` returns ``{"batch": a
    right-padded batch of every prompt's G answers (labels on the answers), "advantages": (N,), "stats":
    {...}}``. The reference (the SFT model) gives per-token log-probs for the KL term; with ``iterations`` μ > 1
    a rollout is kept for μ steps and its sampling-time log-probs make the ratio of the clipped objective."""

    loss_is_scaled_for_ga = False  # a mean over answers; the Trainer divides by the accumulation steps
    stage = "GRPO"

    def __init__(self, *args, rollout, reference=None, **kwargs):
        super().__init__(*args, **kwargs)
        self.rollout, self.reference = rollout, reference
        self._cache: dict = {}
        self._stats: list = []

    def _get_train_sampler(self, train_dataset=None):
        if self.args.iterations == 1:
            return super()._get_train_sampler(train_dataset)
        chunk = self.args.per_device_train_batch_size * self.args.gradient_accumulation_steps * self.args.world_size
        return RepeatChunks(len(train_dataset or self.train_dataset), chunk, self.args.iterations, self.args.seed)

    def _token_logps(self, model, batch):
        inputs = {k: v for k, v in batch.items() if k not in ("labels", "span_ids", "loss_weights")}
        return token_logps(model(**inputs).logits, batch["labels"])

    def _rollout(self, model, indices: list[int], device) -> dict:
        key = tuple(indices)
        if key in self._cache:
            data = self._cache[key]
            data["uses"] += 1
            if data["uses"] >= self.args.iterations:
                del self._cache[key]
            return data
        data = self.rollout(indices, self.state.global_step)
        data["batch"] = {k: (v.to(device) if hasattr(v, "to") else v) for k, v in data["batch"].items()}
        with torch.no_grad():
            if self.args.beta:
                self.reference.to(device)
                data["ref"] = self._token_logps(self.reference, data["batch"])[0]
            if self.args.iterations > 1:
                data["old"] = self._token_logps(model, data["batch"])[0]
                data["uses"] = 1
                self._cache[key] = data
        return data

    def compute_loss(self, model, inputs, return_outputs=False, num_items_in_batch=None):
        device = inputs["index"].device
        data = self._rollout(model, inputs["index"].tolist(), device)
        logps, mask = self._token_logps(model, data["batch"])
        old = data.get("old", logps.detach())
        ref = data.get("ref", logps.detach())
        loss, stats = grpo_loss(logps, old, ref, mask, data["advantages"].to(device), beta=self.args.beta,
                                clip_eps=self.args.clip_eps)
        if model.training:
            check_finite(loss, "GRPO", self.state.global_step)
            if data.get("uses", 1) == 1:  # the rollout's own numbers once, not again on its reuses
                stats = {**stats, **data["stats"]}
            self._stats.append(stats)
        return loss

    def log(self, logs, start_time=None):
        """Adds the mean of the rollouts' ``reward``, ``reward_std``, ``parse_rate`` and the loss's ``kl``,
        ``clip_ratio`` since the last log."""
        if self._stats and "loss" in logs:
            keys = dict.fromkeys(k for st in self._stats for k in st)
            for k in keys:
                vals = [st[k] for st in self._stats if k in st]
                logs = {**logs, k: sum(vals) / len(vals)}
            self._stats.clear()
        return super().log(logs, start_time)


def restore_weights(model, checkpoint) -> None:
    """Load a checkpoint's weights through ``from_pretrained`` (with the model's key conversion).

    transformers 5.27's resume path loads ``model.safetensors`` with a plain ``load_state_dict``, but
    ``save_pretrained`` writes some models (Qwen2.5-VL) in their original hub key layout: every key then
    misses and the run silently resumes from the *initial* weights (tests/test_train_cli.py caught it).
    """
    if hasattr(model, "peft_config"):
        return  # adapters resume through peft's own loader
    fresh = type(model).from_pretrained(str(checkpoint), dtype=next(model.parameters()).dtype)
    missing, _ = model.load_state_dict(fresh.state_dict(), strict=False)
    if missing:
        raise RuntimeError(f"checkpoint {checkpoint} lacks {len(missing)} weights, e.g. {missing[0]}")


def train(trainer: Trainer, output_dir):
    """``trainer.train()``, resuming from the last checkpoint in ``output_dir`` if there is one.

    Returns ``(TrainOutput, checkpoint resumed from or None)``."""
    import logging

    from llavida_core.modelio.saved import last_checkpoint
    from llavida_core.training.progress import use_stage_progress

    use_stage_progress(trainer, getattr(trainer, "stage", "train").lower())
    resume = last_checkpoint(output_dir)
    if resume is None:
        return trainer.train(), None
    restore_weights(trainer.model, resume)
    if trained_to_the_end(resume):
        return finished_run(trainer, resume, output_dir), resume
    log = logging.getLogger("transformers.trainer")
    level = log.level
    log.setLevel(logging.ERROR)  # its own (failed) weight load warns about every key; weights are restored above
    try:
        return trainer.train(resume_from_checkpoint=resume), resume
    finally:
        log.setLevel(level)


def trained_to_the_end(checkpoint) -> bool:
    """The checkpoint is the run's last step (``global_step`` reached ``max_steps``): a kill after it was written
    left nothing to train. ``Trainer.train(resume_from_checkpoint=...)`` would take one more, phantom step
    (``max_steps + 1``, another checkpoint, another SFT selection than the uninterrupted run's)."""
    import json
    from pathlib import Path

    state = json.loads((Path(checkpoint) / "trainer_state.json").read_text(encoding="utf-8"))
    return 0 < int(state.get("max_steps") or 0) <= int(state["global_step"])


def finished_run(trainer: Trainer, checkpoint, output_dir):
    """What ``trainer.train()`` leaves after its last step, from that step's checkpoint: the state (step, log),
    the weights (adapters too), the checkpoints the Trainer keeps (a kill may have come mid-rotation); nothing
    is trained, so the output has no metrics."""
    from pathlib import Path

    from transformers.trainer_callback import TrainerState
    from transformers.trainer_utils import TrainOutput, rotate_checkpoints

    trainer.state = TrainerState.load_from_json(str(Path(checkpoint) / "trainer_state.json"))
    if hasattr(trainer.model, "peft_config"):
        from peft import set_peft_model_state_dict
        from safetensors.torch import load_file

        set_peft_model_state_dict(trainer.model, load_file(str(Path(checkpoint) / "adapter_model.safetensors")))
    check_finite_weights(trainer.model, getattr(trainer, "stage", "training"), trainer.state.global_step)
    if trainer.args.should_save:  # the main process, as the Trainer's own rotation
        rotate_checkpoints(str(output_dir), trainer.args.save_total_limit)
    return TrainOutput(trainer.state.global_step, None, {})
