"""`llavida train` end to end on the test preset: outputs, resume, a killed run, 2 processes, errors."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from llavida_core.cli import main
from llavida_core.config import resolve
from llavida_core.plugins import load_registry

pytestmark = pytest.mark.slow
SFT_STEPS = 4  # the test profile's sft.max_steps


def _weights(checkpoint_dir: Path) -> dict:
    from safetensors.torch import load_file

    return load_file(str(checkpoint_dir / "model.safetensors"))


def _exit_code(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    return exc.value.code, capsys.readouterr().err


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "run"
    try:
        main(["train", "--backbone", "qwen25vl", "--preset", "test", "--output", str(out)])
    except SystemExit as exc:  # typer's standalone mode exits 0 on success
        assert exc.code in (0, None)
    return out


def _copy_built(run_dir: Path, dest: Path) -> Path:
    """A new run directory sharing the built dataset (same config, so the build stage is skipped)."""
    dest.mkdir(parents=True)
    shutil.copy(run_dir / "config.yaml", dest / "config.yaml")
    shutil.copytree(run_dir / "dataset", dest / "dataset")
    return dest


def test_outputs_of_a_full_run(run_dir):
    for sub in ("dataset/metadata.json", "sft/model/config.json", "sft/model/llavida_training.json",
                "sft/selection.json", "pairs/pairs.jsonl", "pairs/summary.json", "tpo/model/config.json",
                "eval/report.json", "eval/report.md", "eval/sft_answers.jsonl", "eval/tpo_answers.jsonl"):
        assert (run_dir / sub).is_file(), sub
    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert cfg["profile"] == "test" and cfg["backbone"] == "qwen25vl" and cfg["sft"]["lambda_weight"] == 1.2
    report = json.loads((run_dir / "eval" / "report.json").read_text())
    assert set(report) == {"stages", "standstill", "baselines", "pairs", "perception", "sft_checkpoint",
                           "comparisons", "samples", "untrained"}
    assert report["samples"] == {"evaluated": 8, "of": 40, "split": "val", "subset": "first"}
    assert report["untrained"] == {"tpo": "not trained: TPO made 0 pairs, so its model is the SFT model copied"}
    assert set(report["stages"]) == {"sft", "tpo"} and "constant-velocity" in report["baselines"]
    assert set(report["pairs"]) == {"count", "dropped", "mean_gap_m", "rejected_unparsed", "drop_reasons"}
    assert report["perception"] == "gt" and report["sft_checkpoint"].startswith("checkpoint-")
    cv = report["baselines"]["constant-velocity"]
    assert cv["uniad"]["l2"]["avg"] > 0 and cv["coverage"]["complete"]
    for stage in ("sft", "tpo"):
        cov = report["stages"][stage]["coverage"]  # unparsed answers are counted, not fatal
        n = len((run_dir / "eval" / f"{stage}_answers.jsonl").read_text().splitlines())
        scored = (report["stages"][stage]["uniad"] or {}).get("num_samples", 0)
        assert scored + cov["unparsed"] + cov["missing"] == n == 8
    summary = json.loads((run_dir / "sft" / "train_summary.json").read_text())
    assert summary["steps"] == SFT_STEPS and summary["tokens_per_s"] > 0
    selection = json.loads((run_dir / "sft" / "selection.json").read_text())
    assert selection["criterion"] == "val_l2" and len(selection["candidates"]) == 2
    trained = json.loads((run_dir / "sft" / "model" / "llavida_training.json").read_text())
    assert trained["data_options"]["prompt"]["layout"] == "schema_first"
    assert "## Figures" in (run_dir / "eval" / "report.md").read_text() or \
        "constant-velocity" in (run_dir / "eval" / "report.md").read_text()
    # the verdict: unparsed answers scored as standing still, so it covers every evaluated sample
    for stage in ("sft", "tpo"):
        block = report["standstill"][stage]
        assert block["uniad"]["num_samples"] == 8 and 0 <= block["parse_rate"] <= 1
    text = (run_dir / "eval" / "report.md").read_text()
    assert text.splitlines()[4] == "## Verdict" and "wiring check" in text.splitlines()[2]
    assert "**SFT+TPO**: not trained" in text and "**SFT**: avg L2" in text and "constant velocity" in text
    assert text.count("\n# ") == 0 and "8 of 40 val samples (subset: first)" in text  # one document
    assert "dropped 4: no_parse 4" in text
    assert (run_dir / "eval" / "l2_horizons.png").stat().st_size > 1000


def test_comparisons_pair_the_stages_on_their_per_sample_scores(run_dir):
    from llavida_core.evaluation import per_sample, stats

    report = json.loads((run_dir / "eval" / "report.json").read_text())
    comparisons = report["comparisons"]
    # TPO did not train (0 pairs): it is compared with nothing; SFT is compared with the baselines
    assert set(comparisons) == {"sft_vs_constant-velocity"}
    entry = comparisons["sft_vs_constant-velocity"]
    assert entry["a"] == "constant-velocity" and entry["b"] == "SFT" and entry["samples"] == 8
    sft = per_sample.read(run_dir / "eval" / "sft_per_sample.npz")
    cv = per_sample.read(run_dir / "eval" / "baselines" / "constant-velocity_per_sample.npz")
    again = stats.paired(per_sample.sample_avg_l2(cv, "uniad"), per_sample.sample_avg_l2(sft, "uniad"))
    block = entry["uniad_l2"]
    assert block["rel_low"] == pytest.approx(again.rel_low) and block["rel_high"] == pytest.approx(again.rel_high)
    # the per-sample scores average to the reported verdict numbers
    assert block["mean_b"] == pytest.approx(report["standstill"]["sft"]["uniad"]["l2"]["avg"])
    assert block["mean_a"] == pytest.approx(report["baselines"]["constant-velocity"]["uniad"]["l2"]["avg"])
    assert block["verdict"] in block["sentence"] and block["sentence"] in (run_dir / "eval" / "report.md").read_text()
    assert not sft["parsed"].any()  # the test model parses nothing: every sample scored as standing still


def test_rerun_skips_every_complete_stage(run_dir, capsys):
    before = (run_dir / "eval" / "report.json").read_bytes()
    code, err = _exit_code(["train", "--backbone", "qwen25vl", "--preset", "test", "--output", str(run_dir)], capsys)
    assert code in (0, None)
    assert err.count("complete, skipped") == 5
    assert (run_dir / "eval" / "report.json").read_bytes() == before


@pytest.mark.parametrize("cut_short", [False, True], ids=["killed-after-checkpoint-2", "checkpoint-4-cut-short"])
def test_killed_sft_resumes_from_its_checkpoint_and_matches(run_dir, tmp_path, capsys, cut_short):
    """Killed after checkpoint-2; or killed while checkpoint-4 was written (its trainer_state.json cut short),
    which is skipped with a note. Either way the rerun resumes from checkpoint-2 and matches."""
    from training_fixtures import StopAfterSteps

    from llavida_core.training.stages import run_recipe as run

    dest = _copy_built(run_dir, tmp_path / "run")
    cfg = resolve(overrides={"backbone": "qwen25vl", "preset": "test"})
    registry = load_registry()
    with pytest.raises(KeyboardInterrupt):
        run(dest, cfg, registry, ["build", "sft"], callbacks={"sft": [StopAfterSteps(SFT_STEPS if cut_short else 2)]})
    assert not (dest / "sft").exists()
    assert (dest / ".partial" / "sft" / "trainer" / "checkpoint-2").is_dir()
    if cut_short:
        state = dest / ".partial" / "sft" / "trainer" / f"checkpoint-{SFT_STEPS}" / "trainer_state.json"
        state.write_text(state.read_text()[:40])
    assert run(dest, cfg, registry, ["build", "sft"]) == {"build": "skipped", "sft": "done"}
    assert ("skipping incomplete checkpoint" in capsys.readouterr().err) == cut_short
    summary = json.loads((dest / "sft" / "train_summary.json").read_text())
    assert summary["resumed_from"] == "checkpoint-2" and summary["steps"] == SFT_STEPS
    final = f"checkpoint-{SFT_STEPS}"
    a, b = _weights(dest / "sft" / "trainer" / final), _weights(run_dir / "sft" / "trainer" / final)
    for key in a:
        assert torch.allclose(a[key], b[key], atol=1e-6), key


def test_two_process_cpu_run_matches_one_process(run_dir, tmp_path):
    """accelerate launch --multi_gpu --num_processes 2 on the CPU (torch.distributed processes over gloo; the
    GPU-free spelling of docs/recipe.md "Several processes"), the whole job: SFT per-device 1 x 2 ranks == 1
    process with 2 accumulation steps; pairs sampled over both ranks and gathered == one process's; the same
    report. (tests/test_training_grpo.py runs GRPO under torchrun.)"""
    dest = _copy_built(run_dir, tmp_path / "run")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", "2",
           "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", "29517",
           "-m", "llavida_core.cli", "train", "--backbone", "qwen25vl", "--preset", "test", "--output", str(dest)]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=400, check=False)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((dest / "sft" / "train_summary.json").read_text())
    assert summary["processes"] == 2 and summary["steps"] == SFT_STEPS
    final = f"checkpoint-{SFT_STEPS}"
    a, b = _weights(dest / "sft" / "trainer" / final), _weights(run_dir / "sft" / "trainer" / final)
    for key in a:
        assert torch.allclose(a[key], b[key], atol=1e-5, rtol=1e-4), key
    two = [json.loads(line) for line in (dest / "pairs" / "samples.jsonl").read_text().splitlines()]
    one = [json.loads(line) for line in (run_dir / "pairs" / "samples.jsonl").read_text().splitlines()]
    assert len(two) == len(one) > 1 and all(len(r["texts"]) == len(o["texts"]) for r, o in zip(two, one))
    assert [r["sample_token"] for r in two] == [r["sample_token"] for r in one]
    report_two = json.loads((dest / "eval" / "report.json").read_text())
    report_one = json.loads((run_dir / "eval" / "report.json").read_text())
    assert report_two["standstill"].keys() == report_one["standstill"].keys()
    for stage in report_one["standstill"]:
        assert report_two["standstill"][stage]["parse_rate"] == report_one["standstill"][stage]["parse_rate"]
        for protocol in ("stp3", "uniad"):
            assert report_two["standstill"][stage][protocol]["l2"]["avg"] == pytest.approx(
                report_one["standstill"][stage][protocol]["l2"]["avg"], abs=1e-3)


def _hand_made_pairs(dest: Path, n: int = 4) -> None:
    """RUN/pairs/pairs.jsonl with the GT answer as y+ and a 3 m shifted one as y- (the test preset's untrained
    SFT model samples no parsed pair)."""
    import numpy as np

    from llavida_core.answer import format_answer, parse_answer
    from llavida_core.data.dataset import load_dataset
    from llavida_core.modelio.samples import load_samples
    from llavida_core.training.pairs import write_pairs

    rows = []
    for s in load_samples(load_dataset(dest / "dataset"), "train")[:n]:
        gt = parse_answer(s.answer)
        rows.append({"sample_token": s.token, "prompt": s.messages, "images": s.image_paths, "chosen": s.answer,
                     "rejected": format_answer(gt.trajectory + np.array([3.0, 0.0]), gt.meta_actions, direct=True),
                     "chosen_d": 0.0, "rejected_d": 3.0, "k": 2, "num_parsed": 2, "seed": 0})
    (dest / "pairs").mkdir()
    write_pairs(dest / "pairs" / "pairs.jsonl", rows)


def test_tpo_trains_on_pairs_with_vision_frozen(run_dir, tmp_path):
    """Hand-made pairs (GT answer vs a shifted one): the language model moves, the vision tower does not."""
    from llavida_core.training.pipeline import Pipeline
    from llavida_core.training.stages import Runtime
    from llavida_core.training.tpo import run_tpo

    dest = _copy_built(run_dir, tmp_path / "run")
    shutil.copytree(run_dir / "sft", dest / "sft")
    _hand_made_pairs(dest)
    cfg = resolve(overrides={"backbone": "qwen25vl", "preset": "test"})
    pipe = Pipeline(dest, cfg, {})
    pipe.ctx.runtime = Runtime(pipe.ctx, load_registry())
    pipe.ctx.work = dest / ".partial" / "tpo"
    pipe.ctx.work.mkdir(parents=True)
    (dest / "pairs" / "COMPLETE").write_text("{}")
    run_tpo(pipe.ctx)
    summary = json.loads((pipe.ctx.work / "train_summary.json").read_text())
    assert summary["pairs"] == 4 and summary["steps"] == cfg.tpo.max_steps
    assert summary["model"]["frozen_parts"] == ["vision"]
    before, after = _weights(dest / "sft" / "model"), _weights(pipe.ctx.work / "model")
    # saved in the hub layout (visual.*, model.layers.*) or transformers 5's (model.visual.*, ...)
    vision = [k for k in before if "visual." in k and "merger" not in k]
    language = [k for k in before if "layers." in k and "visual" not in k]
    assert vision and all(torch.equal(before[k], after[k]) for k in vision)
    assert any(not torch.equal(before[k], after[k]) for k in language)
    logs = [entry for entry in summary["log"] if "reward_accuracy" in entry]
    assert logs and 0.0 <= logs[0]["reward_accuracy"] <= 1.0


@pytest.mark.parametrize("argv, needle", [
    (["--backbone", "nope", "--preset", "test"], "unknown backbone 'nope'"),
    (["--backbone", "qwen25vl", "--model", "/does/not/exist"], "model directory not found"),
    (["--backbone", "qwen25vl"], "--preset"),
    (["--backbone", "qwen25vl", "--preset", "test", "--model", "x/y"], "not both"),
    (["--backbone", "qwen25vl", "--preset", "test", "--stages", "sft,foo"], "'foo'"),
    (["--backbone", "qwen25vl", "--preset", "test", "--dataroot", "/no/such/root"], "--dataroot not found"),
    (["--backbone", "qwen25vl", "--preset", "test", "--report-to", "tensorbored"], "sft.report_to.0"),
])
def test_bad_input_is_one_line_exit_2(argv, needle, capsys, tmp_path):
    code, err = _exit_code(["train", *argv, "--output", str(tmp_path / "r")], capsys)
    assert code == 2 and needle in err and err.strip().count("\n") == 0
    assert not (tmp_path / "r").exists()


def test_bad_config_key_names_the_key(capsys, tmp_path):
    bad = tmp_path / "run.yaml"
    bad.write_text("sft:\n  learning_rate: 0.1\n")
    code, err = _exit_code(["train", "--backbone", "qwen25vl", "--preset", "test", "--config", str(bad),
                            "--output", str(tmp_path / "r")], capsys)
    assert code == 2 and "sft.learning_rate" in err and err.strip().count("\n") == 0


def test_cli_exit_code_in_a_real_process(tmp_path):
    res = subprocess.run([sys.executable, "-m", "llavida_core.cli", "train", "--backbone", "nope", "--preset",
                          "test", "--output", str(tmp_path / "r")], capture_output=True, text=True, timeout=120,
                         check=False)
    assert res.returncode == 2 and res.stderr.strip().startswith("error: unknown backbone")
    assert "Traceback" not in res.stderr


def test_eval_perception_bevformer_builds_an_evaluation_variant(run_dir, tmp_path, capsys):
    from nuscenes.nuscenes import NuScenes

    from llavida_plugins.perception_bevformer.noisy import NoiseConfig, make_noisy_detections

    nusc = NuScenes(version="v1.0-mini", dataroot=str(run_dir / "synthetic"), verbose=False)
    det = tmp_path / "results_nusc.json"
    det.write_text(json.dumps(make_noisy_detections(nusc, config=NoiseConfig(missing_samples=0), seed=1)))
    out = tmp_path / "run_bev"
    code, err = _exit_code(["train", "--backbone", "qwen25vl", "--preset", "test", "--output", str(out),
                            "--stages", "build,eval", "--eval-perception", "bevformer", "--detections", str(det)],
                           capsys)
    assert code in (0, None), err
    report = json.loads((out / "eval" / "report.json").read_text())
    assert report["perception"] == f"bevformer:{det.resolve()}"
    meta = json.loads((out / "dataset" / "perception_eval" / "metadata.json").read_text())
    assert meta["perception"]["source"] == report["perception"]
    train_meta = json.loads((out / "dataset" / "metadata.json").read_text())
    assert train_meta["perception"]["source"] == "gt"  # training stays on gt
    code, err = _exit_code(["train", "--backbone", "qwen25vl", "--preset", "test", "--output", str(tmp_path / "x"),
                            "--detections", str(det)], capsys)
    assert code == 2 and "--eval-perception" in err


def _event_tags(root: Path) -> set[str]:
    """Scalar tags in the TensorBoard event files under ``root`` (TFRecord framing, tensorboardX's proto)."""
    import struct

    from tensorboardX.proto.event_pb2 import Event

    tags = set()
    for path in root.rglob("events.out.tfevents.*"):
        data = path.read_bytes()
        pos = 0
        while pos + 12 <= len(data):
            (length,) = struct.unpack("<Q", data[pos:pos + 8])
            event = Event.FromString(data[pos + 12:pos + 12 + length])
            tags.update(v.tag for v in event.summary.value)
            pos += 12 + length + 4
    return tags


def test_report_to_tensorboard_logs_the_loss_parts_and_tpo_margins(run_dir, tmp_path, capsys):
    dest = tmp_path / "run"
    dest.mkdir()
    shutil.copytree(run_dir / "dataset", dest / "dataset")
    argv = ["train", "--backbone", "qwen25vl", "--preset", "test", "--output", str(dest)]
    code, _ = _exit_code([*argv, "--stages", "build,sft", "--report-to", "tensorboard"], capsys)
    assert code in (0, None)
    from llavida_core.training.pipeline import config_digest

    _hand_made_pairs(dest)
    cfg = resolve(overrides={"backbone": "qwen25vl", "preset": "test"})
    (dest / "pairs" / "COMPLETE").write_text(json.dumps({"stage": "pairs", "config": config_digest(cfg, "pairs")}))
    code, _ = _exit_code([*argv, "--stages", "build,sft,pairs,tpo", "--report-to", "tensorboard"], capsys)
    assert code in (0, None)
    sft = _event_tags(dest / "sft" / "trainer")
    assert {"train/loss", "train/loss_trajectory", "train/loss_meta_action", "train/learning_rate"} <= sft
    tpo = _event_tags(dest / "tpo" / "trainer")
    assert {"train/loss", "train/reward_accuracy", "train/margin"} <= tpo
    # Loggers only watch a run: the same run without them is the same run (its stages are skipped).
    code, err = _exit_code([*argv, "--stages", "build,sft,pairs,tpo"], capsys)
    assert code in (0, None) and "[sft] complete, skipped" in err and "[tpo] complete, skipped" in err


def test_tpo_killed_while_writing_a_checkpoint_resumes_and_matches(run_dir, tmp_path, capsys):
    """TPO (hand-made pairs) killed after checkpoint-2 was written, its trainer_state.json cut short as by a
    kill mid-save: the rerun skips it, resumes from checkpoint-1 and ends with the uninterrupted weights."""
    from training_fixtures import StopAfterSteps

    from llavida_core.training.pipeline import config_digest
    from llavida_core.training.stages import run_recipe

    cfg = resolve(overrides={"backbone": "qwen25vl", "preset": "test"})
    dests = []
    for name in ("whole", "killed"):
        dest = _copy_built(run_dir, tmp_path / name)
        shutil.copytree(run_dir / "sft", dest / "sft")
        _hand_made_pairs(dest)
        (dest / "pairs" / "COMPLETE").write_text(json.dumps({"stage": "pairs", "config": config_digest(cfg, "pairs")}))
        dests.append(dest)
    whole, killed = dests
    stages = ["build", "sft", "pairs", "tpo"]
    run_recipe(whole, cfg, load_registry(), stages)
    steps = cfg.tpo.max_steps
    with pytest.raises(KeyboardInterrupt):
        run_recipe(killed, cfg, load_registry(), stages, callbacks={"tpo": [StopAfterSteps(steps)]})
    state = killed / ".partial" / "tpo" / "trainer" / f"checkpoint-{steps}" / "trainer_state.json"
    state.write_text(state.read_text()[:40])
    assert run_recipe(killed, cfg, load_registry(), stages)["tpo"] == "done"
    assert "skipping incomplete checkpoint" in capsys.readouterr().err
    summary = json.loads((killed / "tpo" / "train_summary.json").read_text())
    assert summary["resumed_from"] == "checkpoint-1" and summary["steps"] == steps
    a, b = _weights(killed / "tpo" / "model"), _weights(whole / "tpo" / "model")
    assert a.keys() == b.keys()
    for key in a:
        assert torch.allclose(a[key], b[key], atol=1e-6), key


def _kill_when(cmd, env, log: Path, ready, delay: float, timeout: float = 300) -> bool:
    """Run ``cmd``; ``delay`` s after ``ready(stderr so far)`` holds, SIGKILL it (no cleanup runs). True when it
    was killed, False when it finished first."""
    import signal
    import time

    with log.open("w") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, env=env)
    t_end = time.monotonic() + timeout
    while proc.poll() is None and not ready(log.read_text(errors="replace")) and time.monotonic() < t_end:
        time.sleep(0.02)
    time.sleep(delay)
    if proc.poll() is not None:
        return False
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return True


def test_killed_at_any_instant_the_rerun_ends_with_the_uninterrupted_results(run_dir, tmp_path):
    """SIGKILL at seeded random instants inside every stage of one run directory (synthesis and build, SFT, SFT
    the moment its last checkpoint folder appears (mid-save), pairs, TPO, eval), the same command rerun after
    each kill: the last rerun finishes, and its SFT and TPO weights, samples and report are the uninterrupted
    run's."""
    import random

    dest = tmp_path / "run"
    cmd = [sys.executable, "-m", "llavida_core.cli", "train", "--backbone", "qwen25vl", "--preset", "test",
           "--output", str(dest)]
    env = {**os.environ}
    rng = random.Random(0)
    last_checkpoint = dest / ".partial" / "sft" / "trainer" / f"checkpoint-{SFT_STEPS}"
    plan = [(lambda e: "[build] running" in e, rng.uniform(0.0, 1.5)),
            (lambda e: "[sft] running" in e, rng.uniform(0.0, 1.5)),
            (lambda e: last_checkpoint.exists(), 0.0),
            (lambda e: "[pairs] running" in e, rng.uniform(0.0, 0.05)),
            (lambda e: "[tpo] running" in e, rng.uniform(0.0, 0.4)),
            (lambda e: "[eval] running" in e, rng.uniform(0.0, 0.4))]
    killed = [_kill_when(cmd, env, tmp_path / "stderr.log", ready, delay) for ready, delay in plan]
    assert sum(killed) >= 4, killed  # most kills landed before the run could finish
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=400, check=False)
    assert res.returncode == 0, res.stderr[-3000:]
    for stage in ("sft", "tpo"):
        a, b = _weights(dest / stage / "model"), _weights(run_dir / stage / "model")
        assert a.keys() == b.keys()
        for key in a:
            assert torch.allclose(a[key], b[key], atol=1e-5), (stage, key)
    samples = [json.loads(line)["texts"] for line in (dest / "pairs" / "samples.jsonl").read_text().splitlines()]
    assert samples == [json.loads(line)["texts"]
                       for line in (run_dir / "pairs" / "samples.jsonl").read_text().splitlines()]
    ours, theirs = (json.loads((d / "eval" / "report.json").read_text())["standstill"] for d in (dest, run_dir))
    assert ours.keys() == theirs.keys()
    for stage in ours:
        for protocol in ("stp3", "uniad"):
            assert ours[stage][protocol]["l2"]["avg"] == pytest.approx(theirs[stage][protocol]["l2"]["avg"], abs=1e-6)
    assert not (dest / ".partial").exists()
