"""The grpo stage: online RL from the selected SFT checkpoint (beside TPO; not in the paper).

Every optimizer step takes ``grpo.global_batch`` training prompts (complete GT, as TPO's); for each, the
current policy samples ``group_size`` answers (the shared-prefix sampler of TPO's pairs); the run's composed
reward scores them (``rewards``: l2, collision, format, plugins); advantages are normalised within each
prompt's group; the loss is the clipped policy gradient plus β·KL to the SFT model (per-token k3).
An answer the reward cannot score (no trajectory) gets its group's lowest score minus
``grpo.unparsed_penalty``. Writes ``RUN/grpo/model/`` and ``train_summary.json``.

Sampling is seeded from (seed, optimizer step, the micro-batch's prompt indices), so a resumed run and a
run on several processes draw the same answers as one uninterrupted process.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from llavida_core.answer import parse_answer
from llavida_core.io import write_json
from llavida_core.modelio.samples import load_images
from llavida_core.training.data import TokenCounter


def rollout_seed(seed: int, step: int, indices: list[int]) -> int:
    """The sampling seed of one micro-batch: the same whichever process or resumed run draws it."""
    key = f"{seed}:{step}:{','.join(map(str, indices))}".encode()
    return int(hashlib.sha256(key).hexdigest()[:8], 16)


def group_rewards(scores: list[float | None], penalty: float) -> list[float]:
    """Scores with an unscorable answer (None) at the group's lowest score minus ``penalty``; an all-None
    group is all zero (nothing to prefer)."""
    known = [s for s in scores if s is not None]
    if not known:
        return [0.0] * len(scores)
    floor = min(known) - penalty
    return [floor if s is None else float(s) for s in scores]


class Rollout:
    """``rollout(indices, step)`` of :class:`~llavida_core.training.trainers.OnlineGRPOTrainer`: sample,
    score, encode."""

    def __init__(self, policy, prompts, encoded, targets, reward, cfg, seed: int, counter: TokenCounter):
        self.policy, self.prompts, self.encoded, self.targets = policy, prompts, encoded, targets
        self.reward, self.cfg, self.seed, self.counter = reward, cfg, seed, counter
        self.answers = 0

    def __call__(self, indices: list[int], step: int) -> dict:
        import torch

        from llavida_core.modelio.generation import sample_answers
        from llavida_core.training.loss import group_advantages

        cfg = self.cfg
        texts = sample_answers(self.policy, [self.encoded[i] for i in indices], cfg.group_size, cfg.temperature,
                               cfg.max_new_tokens, rollout_seed(self.seed, step, indices),
                               batch_size=len(indices), top_p=cfg.top_p, desc="GRPO rollout")
        items, advantages, rewards, parsed, spread = [], [], [], 0, []
        for i, group in zip(indices, texts):
            answers = [parse_answer(t) for t in group]
            scores = [self.reward.score(a, self.targets[i]) for a in answers]
            r = group_rewards(scores, cfg.unparsed_penalty)
            advantages += group_advantages(r, cfg.scale_rewards)
            rewards += r
            spread.append(float(np.std(r)))
            parsed += sum(a.trajectory is not None for a in answers)
            images = load_images(self.prompts[i].image_paths)
            items += [self.policy.encode(self.prompts[i].messages, images, answer=t) for t in group]
        batch = self.policy.collate(items, padding_side="right")
        self.counter.add(batch)
        self.answers += len(items)
        return {"batch": batch, "advantages": torch.tensor(advantages, dtype=torch.float32),
                "stats": {"reward": float(np.mean(rewards)), "reward_std": float(np.mean(spread)),
                          "parse_rate": parsed / len(items)}}


class _IndexCollator:
    def __call__(self, items: list[int]) -> dict:
        import torch

        return {"index": torch.tensor(items, dtype=torch.long)}


def run_grpo(ctx) -> None:
    from llavida_core.modelio.samples import encode_prompts
    from llavida_core.training import trainers
    from llavida_core.training.pipeline import world
    from llavida_core.training.sft import prepare_model
    from llavida_core.training.tpo import pick_prompts

    cfg, rt = ctx.config, ctx.runtime
    g = cfg.grpo
    work: Path = ctx.work
    prompts = pick_prompts(rt.samples("train"), g.max_prompts, cfg.seed, cfg.sft.rl_holdout_scenes)
    if not prompts:
        from llavida_core.errors import UserError

        raise UserError(f"{rt.dataset().root}: no train sample has a complete GT trajectory to reward")
    policy = rt.load_stage_model("sft")
    reference = None
    if g.beta:
        reference = rt.backbone.load(str(ctx.final("sft") / "model"), rt.backbone_options).model
        reference.eval().requires_grad_(False)
    model_info = prepare_model(policy, rt.backbone.module_keys, g)
    reward = rt.reward()
    encoded, _ = encode_prompts(policy, prompts)
    counter = TokenCounter()
    rollout = Rollout(policy, prompts, encoded, rt.targets("train", prompts, reward), reward, g, cfg.seed, counter)
    trainer_dir = work / "trainer"
    args = trainers.training_arguments(g, trainer_dir, seed=cfg.seed)
    trainer = trainers.OnlineGRPOTrainer(
        model=policy.model, args=args, train_dataset=list(range(len(prompts))), data_collator=_IndexCollator(),
        processing_class=policy.processor, callbacks=rt.callbacks("grpo"), module_keys=rt.backbone.module_keys,
        rollout=rollout, reference=reference)
    done = rt.train_and_save(trainer, trainer_dir, policy, "grpo", {"reference": "sft/model"})
    if done is None:
        return
    result, resume, seconds = done["result"], done["resume"], done["seconds"]
    processes = world()
    logged = [e for e in trainer.state.log_history if "reward" in e]
    write_json(work / "train_summary.json", {
        "prompts": len(prompts), "steps": trainer.state.global_step, "group_size": g.group_size, "beta": g.beta,
        "clip_eps": g.clip_eps, "iterations": g.iterations, "temperature": g.temperature,
        "rewards": reward.names, "answers_sampled": rollout.answers * processes,
        "reward_first": logged[0]["reward"] if logged else None,
        "reward_last": logged[-1]["reward"] if logged else None,
        "resumed_from": Path(resume).name if resume else None, "seconds": round(seconds, 2),
        "train_runtime_s": result.metrics.get("train_runtime"), "tokens": counter.tokens * processes,
        "processes": processes, "model": model_info, "log": trainer.state.log_history})
