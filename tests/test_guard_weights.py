"""Weights are never silently destroyed or random; checkpoints from elsewhere (HF cache layouts, hostile files
and chat templates) are loaded or refused in one line; resume after a kill just after the last checkpoint is exact."""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from pathlib import Path

import pytest
import torch

from llavida_core import testing
from llavida_core.cli import main
from llavida_core.data.options import BuildOptions
from llavida_core.errors import UserError
from llavida_core.modelio.saved import check_digests, save_model
from llavida_core.plugins import load_registry

BACKBONES = ("qwen25vl", "internvl", "llava_next")


@pytest.fixture(scope="module")
def registry():
    return load_registry()


@pytest.fixture(scope="module")
def saved(registry, tmp_path_factory):
    """Each backbone's test preset saved as a stage saves it (with its training record)."""
    root = tmp_path_factory.mktemp("guard")
    out = {}
    for name in BACKBONES:
        save_model(registry.backbone(name).preset("test"), root / name, backbone=name, data_options=BuildOptions(),
                   stage="sft")
        out[name] = root / name
    return out


def _copy(saved, tmp_path, name="qwen25vl") -> Path:
    model = tmp_path / f"model-{name}"
    shutil.copytree(saved[name], model)
    return model


def _cli(argv, capsys) -> tuple[int, str]:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    return exc.value.code, capsys.readouterr().err


def _one_line(code, err, needle, *, before_load=True):
    """Exit 2 with one line naming the problem; refused before the load, stderr holds nothing else (after it,
    transformers' own progress bar may precede the line)."""
    lines = err.strip().splitlines()
    assert code == 2 and needle in lines[-1] and lines[-1].startswith("error: ") and "Traceback" not in err, err
    assert len(lines) == 1 or not before_load, err


# ---------------------------------------------------------------- dtypes


@pytest.mark.parametrize("option", ["save_dtype: int8", "save_dtype: bool", "dtype: int8", "dtype: float99"])
def test_dtypes_are_float_and_checked_with_the_config(tmp_path, capsys, option):
    config = tmp_path / "run.yaml"
    config.write_text(f"backbone_options:\n  {option}\n")
    code, err = _cli(["train", "--backbone", "qwen25vl", "--preset", "test", "--config", str(config),
                      "--output", str(tmp_path / "run")], capsys)
    _one_line(code, err, f"option {option.split(':')[0]}")
    assert not (tmp_path / "run").exists()  # before any stage (dtype used to fail after SFT had trained)


def test_auto_save_dtype_never_inherits_an_int8_config(saved, tmp_path, capsys):
    model = _copy(saved, tmp_path)
    config = json.loads((model / "config.json").read_text())
    (model / "config.json").write_text(json.dumps({**config, "dtype": "int8"}))
    code, err = _cli(["train", "--backbone", "qwen25vl", "--model", str(model), "--output", str(tmp_path / "run")],
                     capsys)
    _one_line(code, err, "dtype 'int8' is not a float dtype")
    assert not (tmp_path / "run").exists()
    loaded = load_registry().backbone("qwen25vl").preset("test")
    with pytest.raises(UserError, match="save_dtype: 'int8' is not one of"):  # nor when saving, whoever asks
        save_model(loaded, tmp_path / "saved", backbone="qwen25vl", data_options=BuildOptions(), stage="sft",
                   dtype="int8")
    assert not list((tmp_path / "saved").glob("*.safetensors"))


# ---------------------------------------------------------------- weights that are not all there


def _rewrite_weights(model: Path, keep) -> None:
    from safetensors.torch import load_file, save_file

    tensors = load_file(str(model / "model.safetensors"))
    names = sorted(tensors)
    save_file({k: tensors[k] for k in keep(names)}, str(model / "model.safetensors"), metadata={"format": "pt"})


@pytest.mark.parametrize("name", BACKBONES)
@pytest.mark.parametrize("how", ["no tensors", "half the tensors"])
def test_weights_without_some_tensors_are_refused_by_name(registry, saved, tmp_path, capsys, name, how):
    backbone = registry.backbone(name)
    backbone.check_source(str(saved[name]))  # whole: accepted
    model = _copy(saved, tmp_path, name)
    _rewrite_weights(model, (lambda names: []) if how == "no tensors" else (lambda names: names[::2]))
    with pytest.raises(UserError, match="tensors are missing"):  # train --model: before any stage
        backbone.check_source(str(model))
    with pytest.raises(UserError, match=r"of the model's tensors are not in the weights \(\S+\.(weight|bias)"):
        backbone.load(str(model))  # predict --model and every stage's load
    code, err = _cli(["backbones", "inspect", name, "--source", str(model)], capsys)
    _one_line(code, err, "are not in the weights", before_load=False)
    assert "LOAD REPORT" not in err  # transformers' table of what llavida names
    code, err = _cli(["train", "--backbone", name, "--model", str(model), "--output", str(tmp_path / "run")], capsys)
    _one_line(code, err, "tensors are missing")
    assert not (tmp_path / "run").exists()


def test_a_config_that_does_not_fit_its_weights_is_one_line(registry, saved, tmp_path, capsys):
    model = _copy(saved, tmp_path)
    config = json.loads((model / "config.json").read_text())
    config["text_config"]["hidden_size"] = 48  # the weights are 64 wide
    (model / "config.json").write_text(json.dumps(config))
    code, err = _cli(["backbones", "inspect", "qwen25vl", "--source", str(model)], capsys)
    _one_line(code, err, "have another shape in the weights than config.json gives them", before_load=False)
    config["text_config"]["num_attention_heads"] = 0  # cannot be built at all
    (model / "config.json").write_text(json.dumps(config))
    with pytest.raises(UserError, match="config.json: not a valid Qwen2_5_VLForConditionalGeneration config"):
        registry.backbone("qwen25vl").check_source(str(model))
    config["text_config"]["num_hidden_layers"] = 10**6  # minutes and gigabytes to build, even on the meta device
    (model / "config.json").write_text(json.dumps(config))
    t0 = time.perf_counter()
    with pytest.raises(UserError, match="num_hidden_layers 1000000 but the weight files hold 57 tensors"):
        registry.backbone("qwen25vl").check_source(str(model))
    assert time.perf_counter() - t0 < 10


# ---------------------------------------------------------------- divergence on the last step


def _tiny_trainer(tmp_path, *, max_steps: int, save_steps: int = 1, items: int = 8, lora: bool = False):
    from transformers import Qwen2Config, Qwen2ForCausalLM

    from llavida_core.backbone import ModuleKeys
    from llavida_core.config import SFTConfig
    from llavida_core.training.loss import span_weights
    from llavida_core.training.trainers import WeightedSFTTrainer, training_arguments

    torch.manual_seed(0)
    model = Qwen2ForCausalLM(Qwen2Config(vocab_size=40, hidden_size=16, intermediate_size=32, num_hidden_layers=1,
                                         num_attention_heads=2, num_key_value_heads=1))
    data = []
    for i in range(items):
        ids = (torch.arange(10) * (i + 1) % 39 + 1)[None]
        spans = torch.tensor([[0, 0, 0, 4, 4, 4, 3, 3, 1, 1]])
        labels = torch.where(spans == 0, -100, ids)
        data.append({"input_ids": ids, "attention_mask": torch.ones_like(ids), "labels": labels, "span_ids": spans,
                     "loss_weights": span_weights(spans, labels, 1.2)})
    if lora:
        from peft import LoraConfig, get_peft_model

        model = get_peft_model(model, LoraConfig(r=2, lora_alpha=4, target_modules=["q_proj", "v_proj"]))
    keys = ModuleKeys(vision=("none.",), projector=("none.",), language=("model.", "lm_head"))
    conf = SFTConfig(max_steps=max_steps, per_device_batch=1, global_batch=1, lr_llm=1e-2, lr_vision=1e-2,
                     save_steps=save_steps, save_total_limit=2, logging_steps=1)
    args = training_arguments(conf, tmp_path, seed=0, disable_tqdm=True)
    return WeightedSFTTrainer(model=model, train_dataset=data, data_collator=lambda items: items[0],
                              module_keys=keys, args=args)


def test_a_divergence_on_the_last_step_stops_the_stage(tmp_path):
    from llavida_core.training.trainers import train

    trainer = _tiny_trainer(tmp_path, max_steps=2)
    weight = trainer.model.lm_head.weight
    # The forward of step 2 is finite; its update is not (a NaN gradient): no later step's loss would show it.
    weight.register_hook(lambda g: torch.full_like(g, float("nan")) if trainer.state.global_step == 1 else g)
    with pytest.raises(UserError, match=r"SFT step 2: the weights are not finite after the update"):
        train(trainer, tmp_path)
    assert (tmp_path / "checkpoint-1").is_dir() and not (tmp_path / "checkpoint-2").exists()  # never saved


# ---------------------------------------------------------------- a kill just after the last checkpoint


@pytest.mark.parametrize("lora", [False, True], ids=["full", "lora"])
def test_resume_after_a_kill_just_after_the_last_checkpoint_takes_no_phantom_step(tmp_path, lora):
    from training_fixtures import StopAfterSteps

    from llavida_core.training.trainers import train

    whole = _tiny_trainer(tmp_path / "whole", max_steps=4, save_steps=2, lora=lora)
    train(whole, tmp_path / "whole")
    killed = _tiny_trainer(tmp_path / "killed", max_steps=4, save_steps=2, lora=lora)
    killed.add_callback(StopAfterSteps(4))  # raises once checkpoint-4 is whole: the stage is not yet marked
    with pytest.raises(KeyboardInterrupt):
        train(killed, tmp_path / "killed")
    again = _tiny_trainer(tmp_path / "killed", max_steps=4, save_steps=2, lora=lora)
    result, resumed = train(again, tmp_path / "killed")  # the rerun (it took a phantom step 5)
    assert Path(resumed).name == "checkpoint-4" and result.global_step == again.state.global_step == 4
    names = sorted(p.name for p in (tmp_path / "killed").iterdir() if p.name.startswith("checkpoint-"))
    assert names == sorted(p.name for p in (tmp_path / "whole").iterdir() if p.name.startswith("checkpoint-"))
    assert [e["step"] for e in again.state.log_history if "loss" in e] == [1, 2, 3, 4]
    ours, theirs = again.model.state_dict(), whole.model.state_dict()  # in memory: what TPO / GRPO then save
    assert ours.keys() == theirs.keys() and all(torch.equal(ours[k], theirs[k]) for k in theirs)
    start = _tiny_trainer(tmp_path / "x", max_steps=1, lora=lora).model.state_dict()
    assert any(not torch.equal(ours[k], start[k]) for k in start)  # trained, not the initial weights


# ---------------------------------------------------------------- integrity of a run model


@pytest.mark.parametrize("how, needle", [
    ("config.json", "config.json: does not match the sha256"),
    ("tokenizer.json", "tokenizer.json: does not match the sha256"),
    ("processor_config.json", "processor_config.json: does not match the sha256"),
    ("chat_template.jinja", "chat_template.jinja: does not match the sha256"),
    ("remove generation_config.json", "generation_config.json: recorded in llavida_training.json"),
    ("add tokenizer.model", "tokenizer.model: not among the files recorded"),
    ("no weights_sha256", "no weights_sha256"),
    ("record is a list", "expected a JSON object"),
    ("digests not a mapping", "weights_sha256 is not a mapping"),
])
def test_a_run_models_config_and_tokenizer_files_are_checked(saved, tmp_path, how, needle):
    model = _copy(saved, tmp_path)
    check_digests(model)  # as saved: fine
    record = json.loads((model / "llavida_training.json").read_text())
    assert {"config.json", "tokenizer.json", "chat_template.jinja", "generation_config.json"} <= set(
        record["files_sha256"])
    if how.startswith("remove "):
        (model / how.split()[1]).unlink()
    elif how.startswith("add "):
        (model / how.split()[1]).write_bytes(b"planted")
    elif how == "no weights_sha256":
        del record["weights_sha256"]
    elif how == "record is a list":
        record = [record]
    elif how == "digests not a mapping":
        record["weights_sha256"] = ["model.safetensors"]
    else:
        path = model / how
        path.write_text(path.read_text() + " ")  # one more space: still valid, not the same file
    if how in ("no weights_sha256", "record is a list", "digests not a mapping"):
        (model / "llavida_training.json").write_text(json.dumps(record))
    with pytest.raises(UserError, match=needle):
        check_digests(model)


# ---------------------------------------------------------------- a Hugging Face cache snapshot


def _hf_cache(saved, tmp_path) -> Path:
    """``models--org--name/{blobs,snapshots/<hash>}``: the model saved in two shards, every file a relative
    symlink into ``../../blobs/<sha256>``, as huggingface_hub lays out its cache."""
    loaded = load_registry().backbone("qwen25vl").load(str(saved["qwen25vl"]))
    flat = tmp_path / "flat"
    loaded.model.save_pretrained(flat, max_shard_size="700KB")
    loaded.processor.save_pretrained(flat)
    assert (flat / "model.safetensors.index.json").is_file()
    repo = tmp_path / "hub" / "models--org--tiny-qwen"
    snapshot = repo / "snapshots" / ("0" * 40)
    (repo / "blobs").mkdir(parents=True)
    snapshot.mkdir(parents=True)
    for f in flat.iterdir():
        digest = hashlib.sha256(f.read_bytes()).hexdigest()
        shutil.move(str(f), repo / "blobs" / digest)
        (snapshot / f.name).symlink_to(Path("..") / ".." / "blobs" / digest)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text("0" * 40)
    return snapshot


def test_a_hugging_face_cache_snapshot_loads_and_its_shards_must_stay_in_its_tree(registry, saved, tmp_path):
    snapshot = _hf_cache(saved, tmp_path)
    qwen = registry.backbone("qwen25vl")
    assert qwen.check_source(str(snapshot)) == str(snapshot.resolve())
    loaded = qwen.load(str(snapshot))
    original = qwen.load(str(saved["qwen25vl"]))
    assert all(torch.equal(v, loaded.model.state_dict()[k]) for k, v in original.model.state_dict().items())
    outside = tmp_path / "elsewhere.safetensors"
    index = json.loads((snapshot / "model.safetensors.index.json").read_text())
    shard = sorted(set(index["weight_map"].values()))[0]
    shutil.copy(snapshot / shard, outside)
    (snapshot / shard).unlink()
    (snapshot / shard).symlink_to(outside)  # resolves outside the cache's own tree
    with pytest.raises(UserError, match=f"shard '{shard}' is outside the model directory"):
        qwen.check_source(str(snapshot))


# ---------------------------------------------------------------- broken or hostile files from elsewhere


def _deep(n: int = 100_000) -> str:
    return "[" * n + "]" * n


@pytest.mark.parametrize("file, text, needle, before_load", [
    ("tokenizer.json", '{"version": "1.0", "model": 5}', "could not load", False),
    ("tokenizer.json", "{not json", "tokenizer.json: not valid JSON", True),
    ("tokenizer_config.json", "[1, 2]", "tokenizer_config.json: expected a JSON object", True),
    ("tokenizer_config.json", _deep(), "tokenizer_config.json: not valid JSON (nested too deeply)", True),
    ("generation_config.json", "{oops", "generation_config.json: not valid JSON", True),  # was ignored silently
    ("generation_config.json", "[1]", "generation_config.json: expected a JSON object", True),
    ("generation_config.json", '{"max_new_tokens": -5}', "max_new_tokens", False),
    ("config.json", _deep(), "config.json: not valid JSON (nested too deeply)", True),
    ("chat_template.jinja", "{% for x in %}", "chat_template.jinja: chat template does not compile", True),
    ("chat_template.jinja", "{% for i in range(100000) %}{% for j in range(100000) %}x{% endfor %}{% endfor %}",
     "did more than 100,000 operations", False),
])
def test_broken_or_hostile_files_are_one_line(saved, tmp_path, capsys, file, text, needle, before_load):
    model = _copy(saved, tmp_path)
    (model / file).write_text(text)
    t0 = time.perf_counter()
    code, err = _cli(["backbones", "inspect", "qwen25vl", "--source", str(model)], capsys)
    _one_line(code, err, needle, before_load=before_load)
    assert time.perf_counter() - t0 < 60


def test_a_safetensors_header_nested_deeply_is_one_line(saved, tmp_path, capsys):
    import struct

    model = _copy(saved, tmp_path)
    header = ('{"a": {"dtype": "F32", "shape": [1], "data_offsets": [0, 4], "x": ' + _deep() + "}}").encode()
    (model / "model.safetensors").write_bytes(struct.pack("<Q", len(header)) + header + b"\0" * 4)
    code, err = _cli(["backbones", "inspect", "qwen25vl", "--source", str(model)], capsys)
    _one_line(code, err, "model.safetensors: not a readable safetensors file")


def test_a_hostile_training_record_is_one_line(saved, tmp_path):
    from llavida_core.modelio.saved import check_options

    model = _copy(saved, tmp_path)
    (model / "llavida_training.json").write_text(json.dumps({"data_options": ["layout"]}))
    with pytest.raises(UserError, match="data_options is not an object"):
        check_options(model, BuildOptions())
    (model / "llavida_training.json").write_text(_deep())
    with pytest.raises(UserError, match="nested too deeply"):
        check_options(model, BuildOptions())


# ---------------------------------------------------------------- chat templates: same bytes, bounded work


@pytest.mark.parametrize("name", BACKBONES)
def test_the_budgeted_renderer_writes_the_bytes_of_apply_chat_template(registry, name):
    from llavida_core.backbones.encoding import render, strip_image_fields

    loaded = registry.backbone(name).preset("test")
    convs = [testing.messages(1), testing.messages(3),
             [{"role": "system", "content": [{"type": "text", "text": "be brief"}]},
              {"role": "user", "content": "plain string content"},
              {"role": "assistant", "content": [{"type": "text", "text": "### traj: [(0.10, 1.20)]"}]}]]
    for conv in convs:
        for gen in (True, False):
            want = loaded.processor.apply_chat_template(strip_image_fields(conv), tokenize=False,
                                                        add_generation_prompt=gen)
            assert render(loaded.processor, conv, add_generation_prompt=gen) == want


@pytest.mark.parametrize("template, needle", [
    ("{% for i in range(100000) %}{% for j in range(100000) %}x{% endfor %}{% endfor %}", "operations"),
    ("{% set a = [1] * 100000 %}{% for x in a %}{% for y in a %}{{ y }}{% endfor %}{% endfor %}", "operations"),
    ("{% macro f(n) %}{% if n %}{{ f(n - 1) }}{{ f(n - 1) }}{% endif %}{% endmacro %}{{ f(60) }}", "operations"),
    ("{% macro f(n) %}{{ f(n) }}{% endmacro %}{{ f(1) }}", "recursed too deeply"),
    ("{% for x in messages recursive %}{{ loop(messages) }}{% endfor %}", "recursed too deeply"),
    ("{{ 'x' * 1000000000000 }}", "value of over"),
    ("{{ ''.ljust(10 ** 10) }}", "could build a value of over"),
    ("{{ '%999999999s' % '' }}", "format width"),
    ("{{ '{:>{w}}'.format('', w=10 ** 10) }}", "could build a value of over"),
    ("{{ 2 ** 100000000 }}", "power"),
    ("{% set s = 'ab' * 1000000 %}{{ s.replace('', s) }}", "could build a value of over"),
])
def test_a_runaway_chat_template_is_stopped_in_seconds(registry, template, needle):
    from llavida_core.backbones.encoding import render

    loaded = registry.backbone("qwen25vl").preset("test")
    loaded.processor.chat_template = template
    t0 = time.perf_counter()
    with pytest.raises(UserError, match=f"chat template: .*{needle}") as exc:
        render(loaded.processor, testing.messages(1), add_generation_prompt=True)
    assert "\n" not in str(exc.value) and time.perf_counter() - t0 < 10
