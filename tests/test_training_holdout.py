"""sft.rl_holdout_scenes: train scenes SFT leaves out, where TPO / GRPO draw their prompts."""

import json

import numpy as np
import pytest

from llavida_core.errors import UserError
from llavida_core.modelio.samples import Sample
from llavida_core.training.holdout import holdout_scenes, split_train
from llavida_core.training.tpo import pick_prompts


def _samples(scenes=6, per_scene=4):
    out = []
    for i in range(scenes):
        for j in range(per_scene):
            record = {"scene_name": f"scene-{i:04d}", "ego_future": np.zeros((6, 2)).tolist(),
                      "ego_future_mask": [1.0] * 6}
            out.append(Sample(f"s{i}-{j}", [], [], None, record))
    return out


def test_zero_keeps_every_scene_for_both_stages():
    samples = _samples()
    sft, rl, held = split_train(samples, 0, seed=0)
    assert sft == samples and rl == samples and held == []


def test_held_out_scenes_are_disjoint_from_sft_and_seeded():
    samples = _samples()
    sft, rl, held = split_train(samples, 2, seed=3)
    assert len(held) == 2 and len(rl) == 8 and len(sft) == 16
    assert {s.record["scene_name"] for s in rl} == set(held)
    assert not {s.record["scene_name"] for s in sft} & set(held)
    assert split_train(samples, 2, seed=3)[2] == held  # both stages compute the same split
    assert len({tuple(holdout_scenes(samples, 2, seed)) for seed in range(8)}) > 1  # the seed decides


def test_holding_out_every_scene_is_one_line():
    with pytest.raises(UserError, match="sft.rl_holdout_scenes: 6 would leave SFT no scene"):
        split_train(_samples(), 6, seed=0)


def test_rl_prompts_come_from_the_held_out_scenes_only():
    samples = _samples()
    held = set(holdout_scenes(samples, 2, seed=1))
    prompts = pick_prompts(samples, 3, seed=1, holdout_scenes=2)
    assert len(prompts) == 3 and {p.record["scene_name"] for p in prompts} <= held
    assert len(pick_prompts(samples, None, seed=1)) == len(samples)


def test_config_refuses_a_negative_count():
    from llavida_core.config import resolve

    with pytest.raises(Exception, match="rl_holdout_scenes"):
        resolve(overrides={"backbone": "qwen25vl", "preset": "test", "sft": {"rl_holdout_scenes": -1}})


def test_a_run_trains_sft_without_the_held_out_scene_and_samples_prompts_from_it(tmp_path):
    from llavida_core.cli import main
    from llavida_core.data.dataset import Dataset

    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exc:
        main(["train", "--backbone", "qwen25vl", "--preset", "test", "--output", str(out), "--stages",
              "build,sft,pairs", "--set", "data.synthetic.scenes=3", "--set", "sft.rl_holdout_scenes=1"])
    assert exc.value.code in (0, None)
    records = list(Dataset(out / "dataset").records("train"))
    by_scene = {}
    for r in records:
        by_scene.setdefault(r["scene_name"], set()).add(r["sample_token"])
    assert len(by_scene) == 2
    summary = json.loads((out / "sft" / "train_summary.json").read_text())
    (held,) = summary["rl_holdout_scenes"]
    assert summary["samples"] + summary["dropped_too_long"] == len(records) - len(by_scene[held])
    sampled = [json.loads(line)["sample_token"] for line in (out / "pairs" / "samples.jsonl").open()]
    assert sampled and set(sampled) <= by_scene[held]
    assert json.loads((out / "pairs" / "summary.json").read_text())["rl_holdout_scenes"] == 1
