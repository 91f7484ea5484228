"""Composable rewards, the GRPO loss and trainer, and the grpo stage of `llavida train` (test preset)."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import brevity_reward
import numpy as np
import pytest
import torch

from llavida_core.answer import format_answer, parse_answer
from llavida_core.config import resolve
from llavida_core.errors import UserError
from llavida_core.plugins import load_registry
from llavida_core.reward import CollisionReward, ComposedReward, FormatReward, L2Reward, Target, compose

GT = np.array([[0.0, 2.0], [0.0, 4.0], [0.0, 6.0], [0.0, 8.0], [0.0, 10.0], [0.0, 12.0]])
MASK = np.ones((6, 2))
MEAN = (("ACCELERATE", "STRAIGHT"),) * 3


def answer(traj) -> str:
    return format_answer(np.asarray(traj, dtype=np.float64), [list(a) for a in MEAN], direct=True)


def occupancy(cells: dict[int, list[tuple[int, int]]], protocol: str) -> np.ndarray:
    """Packed stored maps (6, 200, 25) with the given metric-frame cells (row = forward, col = lateral)
    occupied at each step; ST-P3 stores its maps flipped on both axes (docs/metrics.md)."""
    dense = np.zeros((6, 200, 200), dtype=bool)
    for step, where in cells.items():
        for r, c in where:
            if protocol == "stp3":
                dense[step, 199 - r, 199 - c] = True
            else:
                dense[step, r, c] = True
    return np.packbits(dense, axis=-1)


# ---------------------------------------------------------------- rewards
def test_l2_and_format_rewards_on_known_answers():
    shifted = parse_answer(answer(GT + [1.0, 0.0]))
    assert L2Reward().score(shifted, Target(GT, MASK)) == pytest.approx(-1.0)
    assert L2Reward().score(parse_answer(answer(GT)), Target(GT, MASK)) == 0.0
    assert L2Reward().score(parse_answer("no trajectory here"), Target(GT, MASK)) is None
    assert FormatReward().score(shifted, Target(GT, MASK)) == 1.0
    assert FormatReward().score(parse_answer("no trajectory here"), Target(GT, MASK)) == 0.0


@pytest.mark.parametrize("protocol", ["uniad", "stp3"])
def test_collision_reward_on_a_hand_built_occupancy_map(protocol):
    """An obstacle cell 10 m ahead at step 4: the planned box at (0, 10) m hits it (1 of 6 steps), a plan 5 m
    to the side does not. The GT box at that step already colliding excludes the step (the evaluator's rule)."""
    # row of 10 m ahead: 10 / 0.5 + 99 (the box covers rows 95..104 around the sensor, cols 97..102)
    maps = occupancy({4: [(120, 100)]}, protocol)
    plan = parse_answer(answer(GT))
    side = parse_answer(answer(GT + [5.0, 0.0]))
    gt_elsewhere = GT + [-5.0, 0.0]
    reward = CollisionReward().configure(CollisionReward().parse_options({"protocol": protocol}))
    assert reward.score(plan, Target(gt_elsewhere, MASK, occupancy={protocol: maps})) == pytest.approx(-1 / 6)
    assert reward.score(side, Target(gt_elsewhere, MASK, occupancy={protocol: maps})) == 0.0
    assert reward.score(plan, Target(GT, MASK, occupancy={protocol: maps})) == 0.0  # the GT collides too
    assert reward.score(parse_answer("nothing"), Target(GT, MASK, occupancy={protocol: maps})) is None


def test_composed_reward_is_the_weighted_sum_and_none_when_a_term_cannot_score():
    maps = occupancy({4: [(120, 100)]}, "uniad")
    target = Target(GT + [-5.0, 0.0], MASK, occupancy={"uniad": maps})
    r = ComposedReward([(L2Reward(), 1.0), (CollisionReward(), 0.5), (FormatReward(), 0.1)])
    plan = parse_answer(answer(GT))
    assert r.score(plan, target) == pytest.approx(-5.0 + 0.5 * (-1 / 6) + 0.1)
    assert r.distance(plan, target) == pytest.approx(5.0 - 0.5 * (-1 / 6) - 0.1)
    assert r.score(parse_answer("nothing"), target) is None
    assert r.needs_occupancy and not ComposedReward([(L2Reward(), 1.0)]).needs_occupancy


def test_rewards_config_composes_registered_plugins_and_refuses_bad_terms():
    registry = load_registry()
    cfg = resolve(overrides={"rewards": [{"name": "l2"}, {"name": "collision", "weight": 0.5,
                                                          "options": {"protocol": "stp3"}}]})
    composed = compose(registry, cfg.rewards)
    assert composed.names == ["l2", "collision"] and composed.terms[1][0].protocol == "stp3"
    assert compose(registry, []).names == ["l2"]  # [] = tpo.reward alone
    with pytest.raises(UserError, match="reward"):
        compose(registry, resolve(overrides={"rewards": [{"name": "nope"}]}).rewards)
    with pytest.raises(UserError, match=r"^rewards: collision option protocol: must be one of stp3, uniad, not 'x'$"):
        compose(registry, resolve(overrides={"rewards": [{"name": "collision", "options": {"protocol": "x"}}]}).rewards)
    with pytest.raises(UserError, match=r"^rewards: collision has no option 'radius' \(known: protocol\)$"):
        compose(registry, resolve(overrides={"rewards": [{"name": "collision", "options": {"radius": 1}}]}).rewards)
    with pytest.raises(UserError, match=r"^rewards: l2 takes no options, got a, b$"):
        compose(registry, resolve(overrides={"rewards": [{"name": "l2", "options": {"b": 1, "a": 2}}]}).rewards)
    with pytest.raises(UserError, match="rewards or tpo.reward"):
        resolve(overrides={"rewards": [{"name": "l2"}], "tpo": {"reward": "format"}})
    with pytest.raises(UserError, match="weight"):
        resolve(overrides={"rewards": [{"name": "l2", "weight": float("nan")}]})


def test_tpo_pairs_rank_by_the_composed_reward():
    """Two answers equally far from the GT; the one whose box hits an obstacle becomes y- once the collision
    term is in the reward (with l2 alone they tie and the prompt gives no pair)."""
    from llavida_core.modelio.samples import Sample
    from llavida_core.training.pairs import build_pair, score_samples

    maps = occupancy({4: [(120, 100)]}, "uniad")
    gt = GT + [2.5, 0.0]
    target = Target(gt, MASK, occupancy={"uniad": maps})
    texts = [answer(GT + [5.0, 0.0]), answer(GT)]  # 2.5 m either side of the GT; the second hits the cell
    sample = Sample("tok", [], [], None)
    l2_only = score_samples(ComposedReward([(L2Reward(), 1.0)]), texts, target)
    assert build_pair(sample, texts, l2_only, seed=0) == (None, "tie")
    both = score_samples(ComposedReward([(L2Reward(), 1.0), (CollisionReward(), 1.0)]), texts, target)
    row, _ = build_pair(sample, texts, both, seed=0)
    assert row["chosen"] == texts[0] and row["rejected"] == texts[1]


def test_a_third_party_reward_plugin_works_through_the_hook():
    registry = load_registry(extra_plugins=[(brevity_reward, "brevity")])
    assert registry.items["reward"]["brevity"].plugin == "brevity"
    r = compose(registry, resolve(overrides={"rewards": [{"name": "brevity", "options": {"per_chars": 10}}]}).rewards)
    assert r.score(parse_answer("abcde"), Target(GT, MASK)) == pytest.approx(-0.5)


def test_plugin_modules_env_registers_a_local_module(monkeypatch):
    monkeypatch.setenv("LLAVIDA_PLUGIN_MODULES", "brevity_reward")
    assert "brevity" in load_registry().names("reward")
    monkeypatch.setenv("LLAVIDA_PLUGIN_MODULES", "no_such_module_xyz")
    from llavida_core.errors import PluginError

    with pytest.raises(PluginError, match="no_such_module_xyz"):
        load_registry()


# ---------------------------------------------------------------- the loss and one trainer step
def test_group_advantages_and_unscorable_answers():
    from llavida_core.training.grpo import group_rewards
    from llavida_core.training.loss import group_advantages

    assert group_advantages([1.0, 0.0]) == pytest.approx([1.0, -1.0])
    assert group_advantages([2.0, 2.0, 2.0]) == [0.0, 0.0, 0.0]
    assert group_advantages([3.0, 1.0], scale="none") == pytest.approx([1.0, -1.0])
    assert group_rewards([-0.5, None, -2.0], penalty=1.0) == [-0.5, -3.0, -2.0]
    assert group_rewards([None, None], penalty=1.0) == [0.0, 0.0]


def test_grpo_loss_clips_the_ratio_and_adds_the_kl():
    from llavida_core.training.loss import grpo_loss

    mask = torch.ones(2, 3)
    old = torch.zeros(2, 3)
    adv = torch.tensor([1.0, -1.0])
    logps = torch.full((2, 3), 0.5, requires_grad=True)  # ratio e^0.5 = 1.65 > 1 + eps
    loss, stats = grpo_loss(logps, old, old, mask, adv, beta=0.0, clip_eps=0.2)
    loss.backward()
    # row 0 (A > 0) is clipped at 1.2 (no gradient); row 1 (A < 0) keeps the unclipped ratio (min)
    assert torch.all(logps.grad[0] == 0) and torch.all(logps.grad[1] > 0)
    assert stats["clip_ratio"] == 1.0
    assert loss.item() == pytest.approx((-1.2 + np.exp(0.5)) / 2, rel=1e-5)
    _, stats = grpo_loss(torch.zeros(2, 3), old, old - 1.0, mask, adv, beta=0.1, clip_eps=0.2)
    assert stats["kl"] == pytest.approx(np.exp(-1.0) + 1.0 - 1.0, rel=1e-5)  # k3 with ref - logp = -1


def _tiny(registry):
    backbone = registry.backbone("qwen25vl")
    return backbone, backbone.preset("test", seed=0, options=backbone.parse_options({}))


def _answer_logp(loaded, messages, text) -> float:
    from llavida_core.training.loss import sequence_logps

    batch = loaded.collate([loaded.encode(messages, [], answer=text)], padding_side="right")
    labels = batch.pop("labels")
    inputs = {k: v for k, v in batch.items() if k not in ("span_ids",)}
    with torch.no_grad():
        return float(sequence_logps(loaded.model(**inputs).logits, labels)[0])


def test_one_grpo_step_raises_the_probability_of_the_higher_reward_answer(tmp_path):
    """A toy group of two answers, rewards 1 and 0: after one trainer step the better one is more likely and
    the worse one less (the real trainer, loss and optimizer; the rollout is fixed)."""
    from llavida_core.config import GRPOConfig
    from llavida_core.training import trainers

    registry = load_registry()
    backbone, loaded = _tiny(registry)
    _, reference = _tiny(registry)
    messages = [{"role": "user", "content": [{"type": "text", "text": "Plan the next 3 seconds."}]}]
    good, bad = "turn left slowly", "brake hard now"
    before = (_answer_logp(loaded, messages, good), _answer_logp(loaded, messages, bad))

    def rollout(indices, step):
        from llavida_core.training.loss import group_advantages

        items = [loaded.encode(messages, [], answer=t) for t in (good, bad)]
        return {"batch": loaded.collate(items, padding_side="right"),
                "advantages": torch.tensor(group_advantages([1.0, 0.0])), "stats": {}}

    cfg = GRPOConfig(lr_llm=1e-3, lr_projector=1e-3, max_steps=1, per_device_batch=1, global_batch=1,
                     warmup_ratio=0.0, lr_scheduler="constant", save_steps=10)
    trainer = trainers.OnlineGRPOTrainer(
        model=loaded.model, args=trainers.training_arguments(cfg, tmp_path, seed=0, disable_tqdm=True),
        train_dataset=[0], data_collator=lambda items: {"index": torch.tensor(items)},
        module_keys=backbone.module_keys, rollout=rollout, reference=reference.model.eval())
    trainer.train()
    after = (_answer_logp(loaded, messages, good), _answer_logp(loaded, messages, bad))
    assert after[0] > before[0] and after[1] < before[1]


# ---------------------------------------------------------------- the stage end to end
def _brevity_cfg(**grpo):
    return resolve(overrides={"backbone": "qwen25vl", "preset": "test", "rewards": [{"name": "brevity"}],
                              **({"grpo": grpo} if grpo else {})})


@pytest.fixture(scope="module")
def sft_run(tmp_path_factory):
    """build + sft of the test preset (with the brevity reward in the config: the digests then match)."""
    from llavida_core.training.stages import run_recipe

    out = tmp_path_factory.mktemp("grpo") / "base"
    run_recipe(out, _brevity_cfg(), load_registry(extra_plugins=[(brevity_reward, "brevity")]), ["build", "sft"])
    return out


def _copy(src: Path, dest: Path) -> Path:
    dest.mkdir(parents=True)
    for name in ("config.yaml",):
        shutil.copy(src / name, dest / name)
    for name in ("dataset", "sft"):
        shutil.copytree(src / name, dest / name)
    return dest


def _weights(model_dir: Path) -> dict:
    from safetensors.torch import load_file

    return load_file(str(model_dir / "model.safetensors"))


@pytest.mark.slow
def test_grpo_stage_trains_and_the_eval_scores_it(sft_run, tmp_path):
    from llavida_core.training.stages import run_recipe

    dest = _copy(sft_run, tmp_path / "run")
    registry = load_registry(extra_plugins=[(brevity_reward, "brevity")])
    status = run_recipe(dest, _brevity_cfg(), registry, ["build", "sft", "grpo", "eval"])
    assert status == {"build": "skipped", "sft": "skipped", "grpo": "done", "eval": "done"}
    summary = json.loads((dest / "grpo" / "train_summary.json").read_text())
    assert summary["steps"] == 2 and summary["rewards"] == ["brevity"] and summary["answers_sampled"] == 2 * 2 * 2
    logged = [e for e in summary["log"] if "reward" in e]
    assert logged and all(e["reward"] < 0 and "kl" in e for e in logged)
    a, b = _weights(dest / "grpo" / "model"), _weights(dest / "sft" / "model")
    assert any(not torch.equal(a[k], b[k]) for k in a)  # non-zero advantages moved the weights
    report = json.loads((dest / "eval" / "report.json").read_text())
    assert set(report["stages"]) == {"sft", "grpo"} and report["grpo"]["steps"] == 2
    assert "SFT+GRPO" in (dest / "eval" / "report.md").read_text()


@pytest.mark.slow
def test_grpo_killed_mid_stage_resumes_and_matches(sft_run, tmp_path, capsys):
    """Killed after checkpoint-2 was written, its trainer_state.json cut short as by a kill mid-save: the rerun
    skips it, resumes from checkpoint-1 and ends with the weights of the uninterrupted run."""
    from training_fixtures import StopAfterSteps

    from llavida_core.training.stages import run_recipe

    registry = load_registry(extra_plugins=[(brevity_reward, "brevity")])
    cfg = _brevity_cfg()
    whole, killed = _copy(sft_run, tmp_path / "whole"), _copy(sft_run, tmp_path / "killed")
    stages = ["build", "sft", "grpo"]
    run_recipe(whole, cfg, registry, stages)
    with pytest.raises(KeyboardInterrupt):
        run_recipe(killed, cfg, registry, stages, callbacks={"grpo": [StopAfterSteps(2)]})
    state = killed / ".partial" / "grpo" / "trainer" / "checkpoint-2" / "trainer_state.json"
    state.write_text(state.read_text()[:40])
    assert run_recipe(killed, cfg, registry, stages)["grpo"] == "done"
    assert "skipping incomplete checkpoint" in capsys.readouterr().err
    assert json.loads((killed / "grpo" / "train_summary.json").read_text())["resumed_from"] == "checkpoint-1"
    a, b = _weights(killed / "grpo" / "model"), _weights(whole / "grpo" / "model")
    for key in a:
        assert torch.allclose(a[key], b[key], atol=1e-6), key


@pytest.mark.slow
def test_grpo_with_iterations_reuses_each_rollout(sft_run, tmp_path):
    """μ = 2: each sampled batch serves two optimizer steps: half the answers of μ = 1, and the reuse steps
    log no rollout statistics of their own."""
    from llavida_core.training.stages import run_recipe

    dest = _copy(sft_run, tmp_path / "run")
    (dest / "config.yaml").unlink()  # another grpo config; the sft digest ignores grpo: the copied SFT is reused
    cfg = _brevity_cfg(iterations=2, max_steps=4, save_steps=2)
    run_recipe(dest, cfg, load_registry(extra_plugins=[(brevity_reward, "brevity")]), ["build", "sft", "grpo"])
    summary = json.loads((dest / "grpo" / "train_summary.json").read_text())
    assert summary["steps"] == 4 and summary["answers_sampled"] == 2 * 2 * 2  # 2 rollouts of 2 prompts x G 2
    by_step = {e["step"]: e for e in summary["log"] if "loss" in e}
    assert all("reward" in by_step[s] for s in (1, 3)) and not any("reward" in by_step[s] for s in (2, 4))


@pytest.mark.slow
def test_grpo_on_two_processes_matches_one(sft_run, tmp_path):
    """torchrun --nproc_per_node 2 (gloo): each rank answers its prompt of every step (seeded by step and
    prompt, not by rank), DDP averages; the weights equal one process with 2 accumulation steps."""
    from llavida_core.config import dump_yaml
    from llavida_core.training.stages import run_recipe

    cfg = _brevity_cfg()
    one, two = _copy(sft_run, tmp_path / "one"), _copy(sft_run, tmp_path / "two")
    run_recipe(one, cfg, load_registry(extra_plugins=[(brevity_reward, "brevity")]), ["build", "sft", "grpo"])
    config = tmp_path / "run.yaml"
    config.write_text(dump_yaml(cfg))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "LLAVIDA_PLUGIN_MODULES": "brevity_reward",
           "PYTHONPATH": os.pathsep.join([str(Path(brevity_reward.__file__).parents[1]),
                                          os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29519",
           "-m", "llavida_core.cli", "train", "--config", str(config), "--stages", "build,sft,grpo",
           "--output", str(two)]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=400, check=False)
    assert res.returncode == 0, res.stderr[-3000:]
    s_one = json.loads((one / "grpo" / "train_summary.json").read_text())
    s_two = json.loads((two / "grpo" / "train_summary.json").read_text())
    assert s_two["processes"] == 2 and s_two["steps"] == s_one["steps"] == 2
    assert s_two["answers_sampled"] == s_one["answers_sampled"]
    a, b = _weights(two / "grpo" / "model"), _weights(one / "grpo" / "model")
    for key in a:
        assert torch.allclose(a[key], b[key], atol=1e-5, rtol=1e-4), key


@pytest.mark.slow
def test_grpo_with_lora_checkpointing_and_tensorboard(sft_run, tmp_path):
    """LoRA on the language model, activation checkpointing on (generation runs in eval mode between steps),
    the rollout statistics in TensorBoard; the saved model is the merged one."""
    from test_train_cli import _event_tags

    from llavida_core.training.stages import run_recipe

    dest = _copy(sft_run, tmp_path / "run")
    (dest / "config.yaml").unlink()
    cfg = _brevity_cfg(finetune="lora", gradient_checkpointing=True, report_to=["tensorboard"])
    run_recipe(dest, cfg, load_registry(extra_plugins=[(brevity_reward, "brevity")]), ["build", "sft", "grpo"])
    summary = json.loads((dest / "grpo" / "train_summary.json").read_text())
    assert summary["model"]["finetune"] == "lora" and summary["steps"] == 2
    assert {"train/loss", "train/reward", "train/reward_std", "train/kl", "train/clip_ratio",
            "train/parse_rate"} <= _event_tags(dest / "grpo" / "trainer")
    a, b = _weights(dest / "grpo" / "model"), _weights(dest / "sft" / "model")
    assert a.keys() == b.keys() and any(not torch.equal(a[k], b[k]) for k in a)
