"""The SFT stage (§3.3): span-weighted fine-tuning, then selecting the TPO reference checkpoint.

Writes ``RUN/sft/model/`` (the selected checkpoint, loadable with ``backbone.load``), ``selection.json``
(candidates with their val scores, the choice and why) and ``train_summary.json`` (steps, tokens/s, loss
log). Trainer checkpoints live in ``trainer/``; a rerun after a crash resumes from the last of them.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from llavida_core.errors import UserError
from llavida_core.io import write_json
from llavida_core.modelio import saved
from llavida_core.modelio.samples import encode_sample
from llavida_core.training.data import EncodedDataset, SFTCollator, TokenCounter, sequence_length
from llavida_core.training.holdout import split_train

STANDSTILL = np.zeros((6, 2))


def freeze_parts(model, module_keys, parts) -> int:
    """Set ``requires_grad=False`` on the named parts; returns how many parameters were frozen."""
    from llavida_core.training.trainers import module_part

    n = 0
    for name, p in model.named_parameters():
        if module_part(module_keys, name) in parts:
            p.requires_grad_(False)
            n += p.numel()
    return n


def prepare_model(loaded, module_keys, cfg) -> dict:
    """Freezing and LoRA per config; returns a description for the summary."""
    info = {"finetune": cfg.finetune}
    frozen = [p for p, on in (("vision", cfg.freeze_vision), ("projector", cfg.freeze_projector)) if on]
    if cfg.finetune == "qlora":  # a 4-bit base: norms in fp32, inputs that carry gradients (peft's recipe)
        from peft import prepare_model_for_kbit_training

        loaded.model = prepare_model_for_kbit_training(loaded.model, use_gradient_checkpointing=False)
    if cfg.finetune in ("lora", "qlora"):
        from peft import LoraConfig, get_peft_model

        target = cfg.lora.target or module_keys.lora_target
        loaded.model = get_peft_model(loaded.model, LoraConfig(r=cfg.lora.r, lora_alpha=cfg.lora.alpha,
                                                               lora_dropout=cfg.lora.dropout,
                                                               target_modules=target))
        info["lora_target"] = target
    info["frozen_parameters"] = freeze_parts(loaded.model, module_keys, frozen) if frozen else 0
    info["frozen_parts"] = frozen
    info["trainable_parameters"] = sum(p.numel() for p in loaded.model.parameters() if p.requires_grad)
    return info


def length_filter(loaded, samples, max_length: int | None) -> tuple[list, int]:
    """Samples that fit ``max_length`` tokens (never truncated: a cut could drop the trajectory)."""
    if max_length is None:
        return samples, 0
    keep = [s for s in samples if sequence_length(encode_sample(loaded, s)) <= max_length]
    return keep, len(samples) - len(keep)


def val_score(reward, samples, answers) -> dict:
    """Checkpoint ranking score on val: mean reward distance (the paper's d) over samples with a complete
    GT, an unparseable answer scored as standing still (so a model cannot win by not answering)."""
    from llavida_core.answer import parse_answer

    ds, parsed_ds, n_parsed = [], [], 0
    for s, text in zip(samples, answers):
        if not s.complete_gt:
            continue
        p = parse_answer(text)
        d = reward.distance(p, s.target()) if p.ok else None
        if d is not None:
            n_parsed += 1
            parsed_ds.append(d)
        else:
            from llavida_core.answer import ParsedAnswer

            d = reward.distance(ParsedAnswer(STANDSTILL, None, None), s.target())
        ds.append(d)
    n = len(ds)
    return {"val_l2": float(np.mean(ds)) if n else None,
            "val_l2_parsed": float(np.mean(parsed_ds)) if parsed_ds else None,
            "parse_rate": n_parsed / n if n else None, "samples": n}


def select_checkpoint(ctx, backbone, cands: list[Path], *, val_samples, lora: bool, base_dir, reward,
                      options) -> dict:
    from llavida_core.modelio.generation import greedy_answers
    from llavida_core.modelio.samples import encode_prompts

    cfg = ctx.config
    if cfg.sft.select == "last" or not val_samples:
        why = "config sft.select = last" if cfg.sft.select == "last" else "no val split: the last checkpoint"
        return {"criterion": "last", "reason": why, "selected": cands[-1].name,
                "candidates": [{"checkpoint": c.name, "step": saved.checkpoint_step(c)} for c in cands]}
    rows = []
    for c in cands:
        loaded = saved.load_checkpoint(backbone, c, base_dir=base_dir, lora=lora, options=options)
        enc, prefix = encode_prompts(loaded, val_samples, direct_prefill=cfg.eval.direct_prefill)
        answers = greedy_answers(loaded, enc, cfg.eval.max_new_tokens, batch_size=cfg.eval.batch_size,
                                 prefix=prefix, desc=f"val {c.name}")
        rows.append({"checkpoint": c.name, "step": saved.checkpoint_step(c),
                     **val_score(reward, val_samples, answers)})
    scored = [r for r in rows if r["val_l2"] is not None]
    if not scored:
        return {"criterion": "last", "reason": "no val sample has a complete GT", "selected": cands[-1].name,
                "candidates": rows}
    best = min(scored, key=lambda r: (r["val_l2"], -r["step"]))  # ties: the later checkpoint
    return {"criterion": "val_l2", "reason": "lowest val L2 (unparsed answers scored as standing still) over "
            f"{best['samples']} val samples", "selected": best["checkpoint"], "candidates": rows}


def run_sft(ctx) -> None:
    from llavida_core.training import trainers
    from llavida_core.training.pipeline import is_main, world

    cfg = ctx.config
    rt = ctx.runtime
    backbone, dataset = rt.backbone, rt.dataset()
    work: Path = ctx.work
    train = rt.samples("train")
    if not train:
        raise UserError(f"{dataset.root}: the train split has no records")
    train, _, held_out = split_train(train, cfg.sft.rl_holdout_scenes, cfg.seed)
    loaded = rt.initial_model()
    base_dir = rt.base_model_dir(loaded, work)
    model_info = prepare_model(loaded, backbone.module_keys, cfg.sft)
    train, too_long = length_filter(loaded, train, cfg.sft.max_length)
    counter = TokenCounter()
    data = EncodedDataset(train, lambda s: encode_sample(loaded, s), cache=len(train) <= 20000)
    trainer_dir = work / "trainer"
    args = trainers.training_arguments(cfg.sft, trainer_dir, seed=cfg.seed)
    trainer = trainers.WeightedSFTTrainer(
        model=loaded.model, args=args, train_dataset=data, data_collator=SFTCollator(loaded, args, counter),
        processing_class=loaded.processor, callbacks=rt.callbacks("sft"), module_keys=backbone.module_keys)
    t0 = time.perf_counter()
    result, resume = trainers.train(trainer, trainer_dir)
    seconds = time.perf_counter() - t0
    if not is_main():
        return
    # complete ones only: a kill mid-rotation leaves a half-deleted older one, which no uninterrupted run has
    cands = [c for c in saved.checkpoint_dirs(trainer_dir) if saved.checkpoint_problem(c) is None]
    val = rt.samples("val", limit=cfg.sft.select_max_samples, subset=cfg.sft.select_subset) \
        if cfg.sft.select == "val_l2" else []
    selection = select_checkpoint(ctx, backbone, cands, val_samples=val, lora=cfg.sft.finetune != "full",
                                  base_dir=base_dir, reward=rt.selection_reward(),
                                  options=rt.backbone_options)
    chosen = trainer_dir / selection["selected"]
    best = saved.load_checkpoint(backbone, chosen, base_dir=base_dir, lora=cfg.sft.finetune != "full",
                                 options=rt.backbone_options)
    saved.save_model(best, work / "model", backbone=backbone.name, data_options=dataset.options,
                     stage="sft", extra={"checkpoint": selection["selected"]}, dtype=rt.save_dtype())
    write_json(work / "selection.json", selection)
    processes = world()
    write_json(work / "train_summary.json", {
        "samples": len(train), "dropped_too_long": too_long, "steps": trainer.state.global_step,
        "resumed_from": Path(resume).name if resume else None, "seconds": round(seconds, 2),
        "train_runtime_s": result.metrics.get("train_runtime"),
        # this process's tokens x processes (each process sees its share of every global batch)
        "tokens": counter.tokens * processes, "tokens_per_s": round(counter.tokens * processes / seconds, 1)
        if seconds > 0 and not resume else None,
        "processes": processes, "model": model_info, "rl_holdout_scenes": held_out, "log": trainer.state.log_history})
