"""A newcomer's first hour: a saved model says how to run it, commands end with the answer, the train log is
readable, help fits 80 columns, `--version`, `config show`, and `train --stages` checked before any write."""

from __future__ import annotations

import json
import logging
import re

import pytest
import typer
import yaml
from data_fixtures import run_cli
from typer.testing import CliRunner

from llavida_core.cli import make_app

_MEMO: dict = {}


@pytest.fixture(scope="module")
def demo_like(tmp_path_factory):
    """A dataset shaped like the demo's (front view, schema_first, direct cm_fixed answers) and the qwen25vl
    test preset saved on it as a stage saves it (training record included)."""
    if "demo" not in _MEMO:
        from llavida_core.data.builder import build_dataset
        from llavida_core.data.dataset import load_dataset
        from llavida_core.data.options import BuildOptions
        from llavida_core.data.synth import synthesize
        from llavida_core.modelio.saved import save_model
        from llavida_core.plugins import load_registry

        tmp = tmp_path_factory.mktemp("usability")
        synthesize(tmp / "nus", scenes=2, seed=0, image_size=(64, 36), render_cameras=("CAM_FRONT",))
        options = BuildOptions(prompt={"layout": "schema_first", "views": "front", "answer_format": "cm_fixed"},
                               direct_ratio=1.0)
        build_dataset(tmp / "nus", "v1.0-mini", tmp / "DS", options=options, progress=False)
        save_model(load_registry().backbone("qwen25vl").preset("test"), tmp / "model", backbone="qwen25vl",
                   data_options=load_dataset(tmp / "DS").options, stage="tpo")
        _MEMO["demo"] = (tmp / "DS", tmp / "model")
    return _MEMO["demo"]


def _err_lines(capsys) -> tuple[str, list[str]]:
    captured = capsys.readouterr()
    return captured.out, captured.err.strip().splitlines()


# ---------------------------------------------------------------- 1. a saved model says how to run it


def test_predict_reads_backbone_and_mode_from_the_model(demo_like, tmp_path, capsys):
    ds, model = demo_like
    out = tmp_path / "answers.jsonl"
    code = run_cli(["predict", "--model", str(model), "--dataset", str(ds), "--limit", "2", "--subset", "spread",
                    "--max-new-tokens", "3", "--device", "cpu", "--output", str(out)])
    _, err = _err_lines(capsys)
    assert code == 0, err
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(rows) == 2 and all(r["text"].startswith("### traj-cm:") for r in rows)  # cm_fixed -> compact
    summary = json.loads(next(line for line in err if line.startswith("{")))
    assert summary["mode"] == "compact" and summary["samples"] == 2
    # nothing parses (an untrained model, 3 tokens): said on stderr with the likely cause
    assert err[-1] == ("warning: only 0 of 2 answers parse: 2 answer(s) ran to --max-new-tokens 3 unfinished "
                       "(cut short, or a model that has not learned to stop)")


def test_limit_spread_picks_what_the_eval_stage_picks(demo_like):
    from llavida_core.data.dataset import load_dataset
    from llavida_core.inference.predict import select_samples
    from llavida_core.modelio.samples import pick

    samples = select_samples(load_dataset(demo_like[0]), "val", None)
    n = len(samples)
    assert n >= 4
    assert [s.token for s in pick(samples, 2, "spread")] == [samples[0].token, samples[n // 2].token]
    assert pick(samples, 2, "first") == samples[:2] and pick(samples, n + 5, "spread") == samples


@pytest.mark.parametrize("extra,needle", [
    (["--backbone", "llava_next"], "trained as backbone 'qwen25vl', not --backbone 'llava_next'"),
    (["--mode", "direct"], "trained with answer_format cm_fixed, direct_ratio 1; --mode direct prefills "
                           "'### Correct action:'"),
    (["--limit", "0"], "--limit"),
    (["--subset", "random"], "--subset must be one of first, spread"),
])
def test_a_mismatch_with_the_model_is_one_line_exit_2(demo_like, tmp_path, capsys, extra, needle):
    ds, model = demo_like
    out = tmp_path / "x.jsonl"
    code = run_cli(["predict", "--model", str(model), "--dataset", str(ds), "--output", str(out), *extra])
    _, err = _err_lines(capsys)
    assert code == 2 and len(err) == 1 and needle in err[0] and err[0].startswith("error: "), err
    assert not out.exists()


def test_model_mode_and_refusals_by_answer_format(tmp_path):
    from llavida_core.errors import UserError
    from llavida_core.inference.predict import TrainedWith, resolve_mode

    def trained(fmt, ratio):
        return TrainedWith(tmp_path / "llavida_training.json", "qwen25vl", fmt, ratio)

    assert [trained(f, r).mode for f, r in (("cm_fixed", 1.0), ("compact", 0.0), ("canonical", 1.0),
                                           ("canonical", 0.3))] == ["compact", "compact", "direct", "full"]
    assert resolve_mode(None, None) == "full" and resolve_mode("direct", trained("canonical", 0.0)) == "direct"
    assert resolve_mode("full", trained("cm_fixed", 1.0)) == "full"  # no prefill: always possible
    with pytest.raises(UserError, match="--mode compact prefills '### traj-cm:'.*leave --mode out: direct"):
        resolve_mode("compact", trained("canonical", 1.0))


def test_parse_warning_names_the_likely_cause(tmp_path):
    from llavida_core.inference.predict import TrainedWith, parse_warning

    rows = [{"trajectory": None, "output_tokens": 5}, {"trajectory": None, "output_tokens": 5},
            {"trajectory": [[0, 1]] * 6, "output_tokens": 5}]
    trained = TrainedWith(tmp_path / "llavida_training.json", "qwen25vl", "cm_fixed", 1.0)
    assert parse_warning(rows[1:], "compact", 128, trained, None) is None  # half parse: no warning
    assert "--preset test is an untrained model" in parse_warning(rows, "full", 128, None, "test")
    assert parse_warning(rows, "full", 128, trained, None).endswith(
        "trained with answer_format cm_fixed, direct_ratio 1 (its mode: compact), run with --mode full")
    assert "has not learned the answer form" in parse_warning(rows, "compact", 128, trained, None)


def test_train_reads_the_backbone_of_a_saved_model(demo_like):
    from llavida_core.config import resolve
    from llavida_core.errors import UserError
    from llavida_core.modelio.saved import backbone_of
    from llavida_core.plugins import load_registry
    from llavida_core.training.stages import check_run

    model = demo_like[1]
    cfg = resolve(overrides={"model": str(model)})
    check_run(cfg, load_registry())
    assert cfg.backbone == "qwen25vl"
    assert backbone_of(str(model), "qwen25vl") == "qwen25vl" and backbone_of("org/hub-id", "x") == "x"
    with pytest.raises(UserError, match="not --backbone 'internvl'"):
        backbone_of(str(model), "internvl")


# ---------------------------------------------------------------- 3. commands end with the answer

REPORT = {
    "standstill": {"sft": {"uniad": {"l2": {"avg": 1.3456}}, "stp3": {"l2": {"avg": 0.6543}}, "parse_rate": 0.99,
                           "map": {}},
                   "tpo": {"uniad": {"l2": {"avg": 1.2}}, "stp3": {"l2": {"avg": 0.6}}, "parse_rate": 1.0}},
    "baselines": {"constant-velocity": {"uniad": {"l2": {"avg": 1.68}}, "stp3": {"l2": {"avg": 0.83}}},
                  "ego-mlp": {"uniad": {"l2": {"avg": 2.5}}, "stp3": None}},
    "comparisons": {"tpo_vs_sft": {"uniad_l2": {"sentence": "SFT+TPO vs SFT: UniAD avg L2 -10.8 % [...]: better"}}},
    "samples": {"evaluated": 120, "of": 1196, "split": "val", "subset": "spread"},
    "untrained": {"grpo": "not run"},
}


def test_train_ends_with_the_numbers_of_its_report(tmp_path, capsys):
    from llavida_core.commands.train_cmd import print_summary

    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "report.json").write_text(json.dumps(REPORT))
    print_summary(tmp_path)
    lines = capsys.readouterr().out.splitlines()
    assert lines == ["result on 120 of 1196 val samples (avg L2; unparsed answers scored as standing still):",
                     "  SFT: 1.35 m UniAD / 0.65 m ST-P3, 99 % of answers parse",
                     "  SFT+TPO: 1.20 m UniAD / 0.60 m ST-P3, 100 % of answers parse",
                     "  to beat: constant-velocity 1.68 m UniAD / 0.83 m ST-P3",
                     "  to beat: ego-mlp 2.50 m UniAD / — m ST-P3",
                     "  SFT+TPO vs SFT: UniAD avg L2 -10.8 % [...]: better",
                     f"report: {tmp_path / 'eval' / 'report.md'}"]
    report = {**REPORT, "comparisons": {}, "samples": {}, "untrained": {"tpo": "not trained: TPO made 0 pairs"}}
    (tmp_path / "eval" / "report.json").write_text(json.dumps(report))
    print_summary(tmp_path)
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("result (avg L2") and not any("vs SFT" in line for line in lines)
    assert lines[2].endswith("100 % of answers parse (not trained: TPO made 0 pairs)")
    print_summary(tmp_path / "none")
    assert "no evaluation yet" in capsys.readouterr().out


def test_evaluate_prints_a_summary_unless_json(demo_like, tmp_path, capsys):
    ds = demo_like[0]
    pred = tmp_path / "cvy.json"
    assert run_cli(["baseline", "--kind", "constant-velocity-yaw", "--dataset", str(ds), "--output", str(pred)]) == 0
    capsys.readouterr()
    assert run_cli(["evaluate", "--predictions", str(pred), "--gt-dir", str(ds), "--name", "cvy"]) == 0
    out = capsys.readouterr().out.splitlines()
    n = len(json.loads(pred.read_text()))  # every val sample
    assert re.fullmatch(rf"cvy: avg L2 \d+\.\d\d m UniAD / \d+\.\d\d m ST-P3 on {n} of {n} samples \(100 % parse; "
                        r"0 unparsed, 0 missing\)", out[0]), out
    assert re.fullmatch(r"to beat: constant-velocity \d+\.\d\d m UniAD / \d+\.\d\d m ST-P3", out[1]), out
    assert out[2].startswith("output: not written") and len(out) == 3
    assert run_cli(["evaluate", "--predictions", str(pred), "--gt-dir", str(ds), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["coverage"]["complete"] and f"{result['uniad']['l2']['avg']:.2f}" in out[0]


def test_training_logs_are_numbers_on_stderr_under_one_bar(tmp_path, capsys):
    import torch
    from transformers import Trainer, TrainingArguments
    from transformers.trainer_callback import ProgressCallback, TrainerState

    from llavida_core.training.progress import StageProgress, log_line, use_stage_progress

    line = log_line("sft", 50, 2000, {"loss": 7.26912, "learning_rate": 0.002, "epoch": 0.0588235, "total_flos": 1})
    assert line == '[sft] step 50/2000 {"loss": 7.269, "learning_rate": 0.002, "epoch": 0.05882}'
    args = TrainingArguments(output_dir=str(tmp_path), use_cpu=True, report_to="none")
    trainer = Trainer(model=torch.nn.Linear(2, 2), args=args)
    use_stage_progress(trainer, "sft")
    kinds = [type(c) for c in trainer.callback_handler.callbacks]
    assert StageProgress in kinds and ProgressCallback not in kinds
    progress = next(c for c in trainer.callback_handler.callbacks if isinstance(c, StageProgress))
    state = TrainerState(max_steps=4, global_step=0)
    progress.on_train_begin(args, state, None)
    state.global_step = 2
    progress.on_step_end(args, state, None)
    progress.on_log(args, state, None, logs={"loss": 1.23456})
    progress.on_train_end(args, state, None)
    captured = capsys.readouterr()
    assert captured.out == "" and '[sft] step 2/4 {"loss": 1.235}' in captured.err and "sft: " in captured.err


def test_quiet_libraries_turns_off_load_bars_and_known_noise_only():
    from transformers.utils import logging as hf_logging

    from llavida_core.console import _DropNoisy, quiet_libraries

    def record(message):
        return logging.LogRecord("transformers.x", logging.WARNING, __file__, 1, message, None, None)

    assert hf_logging.is_progress_bar_enabled()
    with quiet_libraries():
        assert not hf_logging.is_progress_bar_enabled()
        handlers = logging.getLogger("transformers").handlers
        assert handlers and all(any(isinstance(f, _DropNoisy) for f in h.filters) for h in handlers)
    assert hf_logging.is_progress_bar_enabled()
    assert not any(isinstance(f, _DropNoisy) for h in logging.getLogger("transformers").handlers for f in h.filters)
    drop = _DropNoisy()
    assert not drop.filter(record("`use_cache=True` is incompatible with gradient checkpointing. Setting ..."))
    assert drop.filter(record("There were missing keys in the checkpoint model loaded: ['lm_head.weight']."))


# ---------------------------------------------------------------- 5. small things users expect


def test_version(capsys):
    from importlib.metadata import version

    assert run_cli(["--version"]) == 0
    assert capsys.readouterr().out.startswith(f"llavida {version('llavida')} (Python 3.")


def test_config_show_prints_the_resolved_config_and_runs_nothing(tmp_path, capsys, monkeypatch):
    from llavida_core.config import resolve

    monkeypatch.chdir(tmp_path)
    user = tmp_path / "run.yaml"
    user.write_text("eval:\n  max_samples: 7\n")
    argv = ["config", "show", "--preset", "tiny", "--config", str(user), "--set", "sft.max_steps=500"]
    assert run_cli(argv) == 0
    shown = yaml.safe_load(capsys.readouterr().out)
    expected = resolve(file=user, overrides={"preset": "tiny", "sft": {"max_steps": 500}}).to_dict()
    assert shown == expected and shown["profile"] == "demo" and shown["eval"]["max_samples"] == 7
    assert run_cli(["config", "show", "--profile", "test"]) == 0
    assert yaml.safe_load(capsys.readouterr().out)["sft"]["max_steps"] == 4
    assert list(tmp_path.iterdir()) == [user]  # nothing written
    assert run_cli(["config", "show", "--set", "sft.nope=1"]) == 2
    _, err = _err_lines(capsys)
    assert err == ["error: config: unknown config key 'sft.nope'"]


def test_profile_help_says_what_each_profile_sets():
    from llavida_core.commands.config_cmd import PROFILE_HELP
    from llavida_core.config import PROFILES

    demo, test = PROFILES["demo"], PROFILES["test"]
    assert PROFILE_HELP.count("paper") and set(PROFILES) == {"paper", "demo", "test"}
    for needle in (f"{demo['data']['synthetic']['scenes']} synthetic scenes",
                   f"{demo['data']['options']['prompt']['views']} view",
                   f"{demo['data']['options']['prompt']['answer_format']} answers",
                   f"SFT {demo['sft']['max_steps']} steps at lr {demo['sft']['lr_llm']:g} "
                   f"(llava_next {demo['backbones']['llava_next']['sft']['lr_llm']:g})",
                   f"eval on {demo['eval']['max_samples']} samples",
                   f"{test['data']['synthetic']['scenes']} scenes, SFT {test['sft']['max_steps']} steps, eval on "
                   f"{test['eval']['max_samples']} samples"):
        assert needle in PROFILE_HELP, needle


def _commands(cmd, path=()):
    yield path, cmd
    for name, sub in getattr(cmd, "commands", {}).items():
        yield from _commands(sub, (*path, name))


def test_every_help_text_reads_whole_at_80_columns(monkeypatch):
    """Rich cut long words with '…' (`--stages build,sft,pairs,tpo,grpo,ev…`) and dropped `[[x, y]]` as markup."""
    monkeypatch.setenv("COLUMNS", "80")
    app = make_app()
    checked = 0
    for path, cmd in _commands(typer.main.get_command(app)):
        out = CliRunner().invoke(app, [*path, "--help"], env={"COLUMNS": "80"}).output
        assert "…" not in out and max(map(len, out.splitlines())) <= 80, (path, out)
        flat = " ".join(re.sub(r"[│╭╮╰╯─]", " ", out).split())
        for param in cmd.params:
            for word in (getattr(param, "help", None) or "").split():
                assert word in flat, f"llavida {' '.join(path)} {param.opts[0]}: {word!r} is not shown whole"
                checked += 1
    assert checked > 500


def test_train_stages_are_checked_before_anything_is_written(tmp_path, capsys):
    run = tmp_path / "run"
    # eval without a model stage scores the baselines (an evaluation variant), but it needs the dataset
    for stages, needle in (("eval", f"the eval stage needs build (not complete in {run}, not among the stages to "
                                    "run); e.g. --stages build,eval"),
                           ("sft,eval", "the sft stage needs build"),
                           ("build,tpo", "the tpo stage needs sft and pairs")):
        code = run_cli(["train", "--backbone", "qwen25vl", "--preset", "test", "--stages", stages, "--output",
                        str(run)])
        _, err = _err_lines(capsys)
        assert code == 2 and len(err) == 1 and needle in err[0], err
        assert not run.exists()  # no config.yaml, no .partial/


def test_stage_prerequisites_count_complete_stages(tmp_path):
    from llavida_core.config import STAGES, RunConfig
    from llavida_core.errors import UserError
    from llavida_core.training.pipeline import MARKER, Pipeline

    pipeline = Pipeline(tmp_path, RunConfig(), dict.fromkeys(STAGES, lambda ctx: None))
    for stage in ("dataset", "sft"):
        (tmp_path / stage).mkdir()
        (tmp_path / stage / MARKER).write_text("{}")
    pipeline.check_prerequisites(["eval"])
    pipeline.check_prerequisites(["grpo", "eval"])
    with pytest.raises(UserError, match=r"the tpo stage needs pairs .*e\.g\. --stages pairs,tpo,eval"):
        pipeline.check_prerequisites(["tpo", "eval"])
    # a pipeline without some stage cannot need it (experiments' build-only one, stage tests' own stages)
    Pipeline(tmp_path / "new", RunConfig(), {"sft": lambda ctx: None}).check_prerequisites(["sft"])


def test_evaluate_summary_parse_rate_counts_answers_not_the_split():
    from llavida_core.summary import evaluate_summary

    block = {"l2": {"avg": 1.0}, "num_samples": 8}
    out = {"uniad": block, "stp3": block, "coverage": {"unparsed": 0, "missing": 872}}
    line = evaluate_summary(out, "m", {}, total=880, others={}, output=None, report=None)[0]
    assert "on 8 of 880 samples (100 % parse; 0 unparsed, 872 missing)" in line
    out["coverage"]["unparsed"] = 8
    line = evaluate_summary(out, "m", {}, total=880, others={}, output=None, report=None)[0]
    assert "(50 % parse; 8 unparsed" in line
