"""The pairs and TPO stages (§3.4).

``pairs``: from the selected SFT checkpoint (the reference, loaded explicitly from ``RUN/sft/model``),
sample K answers per training prompt whose GT mask is complete, score them with the reward plugin and
write ``RUN/pairs/pairs.jsonl`` + ``summary.json`` (+ ``samples.jsonl``: every sample and its distance).

``tpo``: DPO with β from the config on those pairs; policy and reference both start from the SFT
checkpoint, the reference's log-probs computed once up front; vision frozen. Writes ``RUN/tpo/model/``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from llavida_core.backbones.encoding import model_inputs
from llavida_core.io import write_json, write_jsonl
from llavida_core.modelio import saved
from llavida_core.modelio.samples import Sample, load_images
from llavida_core.training.data import EncodedDataset, PairCollator, TokenCounter, sequence_length
from llavida_core.training.holdout import split_train
from llavida_core.training.pairs import (
    build_pair,
    read_pairs,
    score_samples,
    summarize,
    truncate_words,
    write_pairs,
)


def pick_prompts(samples: list[Sample], max_prompts: int | None, seed: int, holdout_scenes: int = 0) -> list[Sample]:
    """Training prompts with a complete GT mask (from the scenes SFT left out, ``sft.rl_holdout_scenes``);
    a seeded subset (in record order) when capped."""
    usable = [s for s in split_train(samples, holdout_scenes, seed)[1] if s.complete_gt]
    if max_prompts is None or len(usable) <= max_prompts:
        return usable
    rng = np.random.default_rng(seed)
    keep = sorted(rng.choice(len(usable), size=max_prompts, replace=False).tolist())
    return [usable[i] for i in keep]


def run_pairs(ctx) -> None:
    # Shared-prefix sampling: each prompt is prefilled once and its cache expanded K ways (the same samples as
    # generate(num_return_sequences=K) in float64; tests/test_inference_sampling.py).
    from llavida_core.modelio.generation import sample_answers
    from llavida_core.modelio.samples import encode_prompts
    from llavida_core.training.pipeline import gather_merge, is_main, rank, world

    cfg, rt = ctx.config, ctx.runtime
    ref = rt.load_stage_model("sft")
    prompts = pick_prompts(rt.samples("train"), cfg.tpo.max_prompts, cfg.seed, cfg.sft.rl_holdout_scenes)
    encoded, prefix = encode_prompts(ref, prompts, direct_prefill=False)
    t0 = time.perf_counter()
    # Every process samples its share of the batches (the same batches and seeds as one process), then all
    # gather; only the main process scores and writes.
    shard = (rank(), world())
    texts = gather_merge(sample_answers(ref, encoded, cfg.tpo.k, cfg.tpo.temperature, cfg.tpo.max_new_tokens,
                                        cfg.seed, batch_size=cfg.tpo.sample_batch, top_p=cfg.tpo.top_p,
                                        prefix=prefix, desc=f"sampling K={cfg.tpo.k}", shard=shard))
    greedy = [None] * len(prompts)
    if cfg.tpo.rejected == "greedy":
        from llavida_core.modelio.generation import greedy_answers

        greedy = gather_merge(greedy_answers(ref, encoded, cfg.tpo.max_new_tokens, batch_size=cfg.tpo.sample_batch,
                                             prefix=prefix, desc="greedy answers", shard=shard))
    seconds = time.perf_counter() - t0
    if not is_main():
        return
    reward = rt.reward()
    rows, drops, all_samples = [], {}, []
    for s, ts, g, target in zip(prompts, texts, greedy, rt.targets("train", prompts, reward)):
        ds = score_samples(reward, ts, target)
        entry = {"sample_token": s.token, "texts": ts, "d": ds}
        if g is not None:
            g = (g, score_samples(reward, [g], target)[0])
            entry["greedy"], entry["greedy_d"] = g
        all_samples.append(entry)
        row, why = build_pair(s, ts, ds, seed=cfg.seed, unparsed=cfg.tpo.unparsed,
                              max_answer_words=cfg.tpo.max_answer_words, min_gap=cfg.tpo.min_gap_m, greedy=g)
        if row is None:
            drops[why] = drops.get(why, 0) + 1
            continue
        if cfg.tpo.max_length is not None:
            images = load_images(s.image_paths)
            long = max(sequence_length(ref.encode(s.messages, images, answer=truncate_words(t, cfg.tpo.max_answer_words)))
                       for t in (row["chosen"], row["rejected"]))
            if long > cfg.tpo.max_length:
                drops["too_long"] = drops.get("too_long", 0) + 1
                continue
        rows.append(row)
    write_pairs(ctx.work / "pairs.jsonl", rows)
    write_jsonl(ctx.work / "samples.jsonl", all_samples)
    n_texts = sum(len(t) for t in texts)
    parsed = sum(d is not None for r in all_samples for d in r["d"])
    write_json(ctx.work / "summary.json", {
        **summarize(rows, drops, len(prompts)), "k": cfg.tpo.k, "temperature": cfg.tpo.temperature,
        "reward": cfg.tpo.reward if not cfg.rewards else [t.model_dump() for t in cfg.rewards], "unparsed": cfg.tpo.unparsed, "min_gap_m": cfg.tpo.min_gap_m,
        "rejected": cfg.tpo.rejected, "samples": n_texts, "rl_holdout_scenes": cfg.sft.rl_holdout_scenes,
        "sample_parse_rate": parsed / n_texts if n_texts else None, "sampling_seconds": round(seconds, 2),
        "reference": "sft/model"})


def reference_logps(ref, items: list[dict], batch_size: int = 4) -> list[tuple[float, float]]:
    """log π_ref(y+|x), log π_ref(y-|x) per pair, from the explicitly loaded reference model."""
    import torch

    from llavida_core.modelio.generation import progress
    from llavida_core.training.loss import sequence_logps

    collate = PairCollator(ref, with_ref=False)
    out: list[tuple[float, float]] = []
    ref.model.eval()
    device = next(ref.model.parameters()).device
    for start in progress(range(0, len(items), batch_size), desc="reference log-probs", unit="batch"):
        chunk = items[start:start + batch_size]
        batch = collate(chunk)
        labels = batch["labels"]
        inputs = {k: (v.to(device) if hasattr(v, "to") else v) for k, v in model_inputs(batch).items()}
        with torch.no_grad():
            logps = sequence_logps(ref.model(**inputs).logits, labels.to(device)).cpu()
        n = len(chunk)
        out.extend((float(logps[i]), float(logps[n + i])) for i in range(n))
    return out


def encode_pair(loaded, row: dict, max_answer_words: int | None) -> dict:
    images = load_images(row["images"])
    return {"chosen": loaded.encode(row["prompt"], images, answer=truncate_words(row["chosen"], max_answer_words)),
            "rejected": loaded.encode(row["prompt"], images,
                                      answer=truncate_words(row["rejected"], max_answer_words))}


def run_tpo(ctx) -> None:
    from llavida_core.training import trainers
    from llavida_core.training.pipeline import is_main, world
    from llavida_core.training.sft import prepare_model

    cfg, rt = ctx.config, ctx.runtime
    rows = read_pairs(ctx.final("pairs") / "pairs.jsonl")
    work: Path = ctx.work
    sft_dir = ctx.final("sft") / "model"
    if not rows:
        # Nothing to prefer: the TPO model is the SFT model, and the summary says so.
        if is_main():
            policy = rt.load_stage_model("sft")
            saved.save_model(policy, work / "model", backbone=rt.backbone.name,
                             data_options=rt.dataset().options, stage="tpo",
                             extra={"note": "no pairs: the SFT model unchanged"}, dtype=rt.save_dtype())
            write_json(work / "train_summary.json", {"pairs": 0, "steps": 0, "note": "no pairs: SFT model copied"})
        return
    policy = rt.load_stage_model("sft")
    reference = rt.backbone.load(str(sft_dir), rt.backbone_options)  # the reference, passed explicitly
    model_info = prepare_model(policy, rt.backbone.module_keys, cfg.tpo)
    items = [encode_pair(policy, r, cfg.tpo.max_answer_words) for r in rows]
    for item, (rc, rr) in zip(items, reference_logps(reference, items)):
        item["ref_logps"] = (rc, rr)
    del reference
    counter = TokenCounter()
    trainer_dir = work / "trainer"
    args = trainers.training_arguments(cfg.tpo, trainer_dir, seed=cfg.seed)
    trainer = trainers.PairwiseDPOTrainer(
        model=policy.model, args=args, train_dataset=EncodedDataset(items, lambda x: x, cache=False),
        data_collator=PairCollator(policy, counter), processing_class=policy.processor,
        callbacks=rt.callbacks("tpo"), module_keys=rt.backbone.module_keys)
    done = rt.train_and_save(trainer, trainer_dir, policy, "tpo", {"reference": "sft/model"})
    if done is None:
        return
    result, resume, seconds = done["result"], done["resume"], done["seconds"]
    processes = world()
    write_json(work / "train_summary.json", {
        "pairs": len(rows), "steps": trainer.state.global_step, "beta": cfg.tpo.beta, "rpo_alpha": cfg.tpo.rpo_alpha,
        "resumed_from": Path(resume).name if resume else None, "seconds": round(seconds, 2),
        "train_runtime_s": result.metrics.get("train_runtime"), "tokens": counter.tokens * processes,
        "tokens_per_s": round(counter.tokens * processes / seconds, 1) if seconds > 0 and not resume else None,
        "model": model_info, "log": trainer.state.log_history})
