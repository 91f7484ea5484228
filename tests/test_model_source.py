"""Saved models load with plain transformers; `--model` is checked before any stage runs; save dtypes."""

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from llavida_core.cli import main
from llavida_core.data.options import BuildOptions
from llavida_core.errors import UserError
from llavida_core.modelio.saved import save_model
from llavida_core.plugins import load_registry

BACKBONES = ("qwen25vl", "internvl", "llava_next")

# Runs in a fresh interpreter: transformers alone loads the directory; every saved tensor must be the
# one the test saved beside it, and llavida must not have been imported.
PLAIN_LOAD = """
import sys, torch
from safetensors.torch import load_file
from transformers import AutoModelForImageTextToText, AutoProcessor
model = AutoModelForImageTextToText.from_pretrained(sys.argv[1])
processor = AutoProcessor.from_pretrained(sys.argv[1])
expected = load_file(sys.argv[2])
loaded = model.state_dict()
bad = [k for k in expected if k not in loaded or not torch.equal(expected[k], loaded[k])]
extra = [k for k in loaded if k not in expected]
assert not bad and not extra, (bad[:3], extra[:3])
assert not [m for m in sys.modules if m.startswith("llavida")]
print(type(model).__name__, type(processor).__name__)
"""


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """Each backbone's test preset saved as a stage saves it, with its state dict beside it."""
    from safetensors.torch import save_file

    root = tmp_path_factory.mktemp("saved")
    out = {}
    for name in BACKBONES:
        loaded = load_registry().backbone(name).preset("test")
        directory = root / name
        save_model(loaded, directory, backbone=name, data_options=BuildOptions(), stage="sft")
        save_file({k: v.contiguous() for k, v in loaded.model.state_dict().items()}, str(root / f"{name}.safetensors"))
        out[name] = directory
    return out


@pytest.mark.parametrize("name, model_class", [
    ("qwen25vl", "Qwen2_5_VLForConditionalGeneration"),
    ("internvl", "InternVLForConditionalGeneration"),
    ("llava_next", "LlavaNextForConditionalGeneration"),
])
def test_saved_model_loads_with_plain_transformers(saved, name, model_class):
    res = subprocess.run([sys.executable, "-c", PLAIN_LOAD, str(saved[name]), str(saved[name].parent / f"{name}.safetensors")],
                         capture_output=True, text=True, timeout=300, check=False)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.split()[0] == model_class


def test_llava_next_keeps_its_pooling_when_llavida_loads_it(saved):
    from llavida_plugins.llava_next.pooling import (
        PooledLlavaNextForConditionalGeneration,
        PooledLlavaNextProcessor,
    )

    config = json.loads((saved["llava_next"] / "config.json").read_text())
    assert config["model_type"] == "llava_next" and config["spatial_pool_stride"] == 2
    loaded = load_registry().backbone("llava_next").load(str(saved["llava_next"]))
    assert isinstance(loaded.model, PooledLlavaNextForConditionalGeneration)
    assert isinstance(loaded.processor, PooledLlavaNextProcessor) and loaded.processor.spatial_pool_stride == 2
    direct = PooledLlavaNextProcessor.from_pretrained(str(saved["llava_next"]))
    assert direct.spatial_pool_stride == 2
    assert direct.image_token_count(900, 1600) == loaded.processor.image_token_count(900, 1600)
    model = PooledLlavaNextForConditionalGeneration.from_pretrained(str(saved["llava_next"]))
    assert model.config.spatial_pool_stride == 2
    original = load_registry().backbone("llava_next").preset("test")
    assert all(torch.equal(v, loaded.model.state_dict()[k]) for k, v in original.model.state_dict().items())


def test_save_dtype_casts_the_saved_weights_only(tmp_path):
    from safetensors import safe_open

    loaded = load_registry().backbone("qwen25vl").preset("test")
    save_model(loaded, tmp_path / "m", backbone="qwen25vl", data_options=BuildOptions(), stage="sft", dtype="bfloat16")
    with safe_open(str(tmp_path / "m" / "model.safetensors"), "pt") as f:
        assert {f.get_tensor(k).dtype for k in f.keys()} == {torch.bfloat16}
    assert json.loads((tmp_path / "m" / "config.json").read_text())["dtype"] == "bfloat16"
    assert next(loaded.model.parameters()).dtype == torch.float32  # the model in memory is untouched
    with pytest.raises(UserError, match="save_dtype"):
        loaded.save(tmp_path / "n", dtype="float99")


def test_auto_save_dtype_is_the_checkpoints_own(saved, tmp_path):
    from llavida_core.config import resolve
    from llavida_core.training.pipeline import Context
    from llavida_core.training.stages import Runtime

    model = tmp_path / "bf16"
    shutil.copytree(saved["qwen25vl"], model)
    config = json.loads((model / "config.json").read_text())
    config["dtype"] = "bfloat16"
    (model / "config.json").write_text(json.dumps(config))

    def runtime(**overrides):
        cfg = resolve(overrides={"backbone": "qwen25vl", **overrides})
        return Runtime(Context(config=cfg, run_dir=tmp_path / "run"), load_registry())

    assert runtime(model=str(model)).save_dtype() == "bfloat16"
    assert runtime(model=str(model), backbone_options={"save_dtype": "float32"}).save_dtype() == "float32"
    assert runtime(preset="test").save_dtype() is None


def _train(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["train", *argv])
    return exc.value.code, capsys.readouterr().err


def _broken(saved, tmp_path, how: str) -> Path:
    model = tmp_path / "model"
    shutil.copytree(saved["qwen25vl"], model)
    if how == "no tokenizer":
        for name in ("tokenizer.json", "tokenizer_config.json"):
            (model / name).unlink()
    elif how == "no processor":
        (model / "processor_config.json").unlink()
    elif how == "no weights":
        (model / "model.safetensors").unlink()
    elif how == "truncated weights":
        data = (model / "model.safetensors").read_bytes()
        (model / "model.safetensors").write_bytes(data[: len(data) // 2])
    elif how == "garbage weights":
        (model / "model.safetensors").write_bytes(b"\xff" * 64)
    elif how == "missing shard":
        weights = model / "model.safetensors"
        index = {"metadata": {}, "weight_map": {"a.weight": "model-00001-of-00002.safetensors",
                                                "b.weight": "model-00002-of-00002.safetensors"}}
        weights.rename(model / "model-00001-of-00002.safetensors")
        (model / "model.safetensors.index.json").write_text(json.dumps(index))
    return model


@pytest.mark.parametrize("how, needle", [
    ("no tokenizer", "no tokenizer"),
    ("no processor", "no processor"),
    ("no weights", "no model weights"),
    ("truncated weights", "model.safetensors: truncated or corrupt"),
    ("garbage weights", "model.safetensors: not a readable safetensors file"),
    ("missing shard", "shard model-00002-of-00002.safetensors is missing"),
])
def test_broken_model_dir_is_refused_before_any_stage(saved, tmp_path, capsys, how, needle):
    model = _broken(saved, tmp_path, how)
    t0 = time.perf_counter()
    code, err = _train(["--backbone", "qwen25vl", "--model", str(model), "--output", str(tmp_path / "run")], capsys)
    assert code == 2 and needle in err and err.strip().count("\n") == 0, err
    assert time.perf_counter() - t0 < 30  # refused at once, not after a build stage
    assert not (tmp_path / "run").exists()


def test_wrong_architecture_is_refused_before_any_stage(saved, tmp_path, capsys):
    code, err = _train(["--backbone", "qwen25vl", "--model", str(saved["llava_next"]),
                        "--output", str(tmp_path / "run")], capsys)
    assert code == 2 and "model_type 'llava_next' is not a checkpoint of backbone qwen25vl" in err
    assert not (tmp_path / "run").exists()


def test_corrupt_weights_at_load_name_the_file(saved, tmp_path):
    model = _broken(saved, tmp_path, "truncated weights")
    with pytest.raises(UserError, match=r"model\.safetensors: truncated or corrupt"):
        load_registry().backbone("qwen25vl").load(str(model))


def test_model_path_is_stored_absolute(saved, tmp_path, monkeypatch):
    from llavida_core.config import resolve
    from llavida_core.training.stages import check_model_source

    monkeypatch.chdir(saved["qwen25vl"].parent)
    cfg = resolve(overrides={"backbone": "qwen25vl", "model": "qwen25vl"})
    check_model_source(cfg, load_registry().backbone("qwen25vl"))
    assert cfg.model == str(saved["qwen25vl"].resolve())


def test_qlora_is_refused_before_any_stage_where_it_cannot_run(saved, tmp_path, capsys):
    import importlib.util

    config = tmp_path / "qlora.yaml"
    config.write_text("sft:\n  finetune: qlora\n")
    code, err = _train(["--backbone", "qwen25vl", "--preset", "test", "--config", str(config),
                        "--output", str(tmp_path / "run")], capsys)
    assert code == 2 and "sft.finetune qlora needs --model" in err
    has_bnb, cuda = importlib.util.find_spec("bitsandbytes") is not None, torch.cuda.is_available()
    if not (has_bnb and cuda):  # this machine cannot run it: one line, exit 2, nothing built
        code, err = _train(["--backbone", "qwen25vl", "--model", str(saved["qwen25vl"]), "--config", str(config),
                            "--output", str(tmp_path / "run")], capsys)
        assert code == 2 and err.strip().count("\n") == 0
        assert ("needs the bitsandbytes package" if not has_bnb else "needs a CUDA GPU") in err
        assert not (tmp_path / "run").exists()
    bad = tmp_path / "tpo.yaml"
    bad.write_text("tpo:\n  finetune: qlora\n")
    code, err = _train(["--backbone", "qwen25vl", "--preset", "test", "--config", str(bad),
                        "--output", str(tmp_path / "run")], capsys)
    assert code == 2 and "tpo.finetune qlora is not supported" in err


def test_qlora_prepares_adapters_on_the_base(saved):
    """The 4-bit load needs CUDA; the model preparation after it runs anywhere: only adapters train."""
    from llavida_core.config import SFTConfig
    from llavida_core.training.sft import prepare_model

    backbone = load_registry().backbone("qwen25vl")
    loaded = backbone.load(str(saved["qwen25vl"]))
    info = prepare_model(loaded, backbone.module_keys, SFTConfig(finetune="qlora"))
    trainable = [n for n, p in loaded.model.named_parameters() if p.requires_grad]
    assert info["finetune"] == "qlora" and trainable and all("lora_" in n for n in trainable)


def test_a_saved_model_whose_weights_changed_is_refused(saved, tmp_path):
    from llavida_core.modelio.saved import check_digests, training_options

    model = tmp_path / "model"
    shutil.copytree(saved["qwen25vl"], model)
    recorded = training_options(model)["weights_sha256"]
    assert set(recorded) == {"model.safetensors"} and len(recorded["model.safetensors"]) == 64
    check_digests(model)  # untouched: fine
    weights = model / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-64:] = bytes(64)  # zero the tail of the last tensor: same size, still a valid file
    weights.write_bytes(bytes(data))
    with pytest.raises(UserError, match=r"model\.safetensors: does not match the sha256"):
        check_digests(model)
