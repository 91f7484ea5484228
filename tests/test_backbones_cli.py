"""`llavida backbones list / inspect` and `plugins list` for the backbones."""

import json
import time

import pytest
from typer.testing import CliRunner

from llavida_core import cli

PAPER_PARAMETERS = {"qwen25vl": 8_292_166_656, "llava_next": 8_355_276_800, "internvl": 8_528_244_736}


def _run(args):
    return CliRunner().invoke(cli.make_app(), args)


def test_plugins_list_json_lists_the_three_backbones():
    out = _run(["plugins", "list", "--json"])
    assert out.exit_code == 0, out.output
    rows = json.loads(out.stdout)
    assert {"llava_next", "qwen25vl", "internvl"} <= {r["name"] for r in rows if r["kind"] == "backbone"}
    assert {"qwen25vl", "internvl"} <= {r["name"] for r in rows if r["kind"] == "template"}


def test_backbones_list_json():
    out = _run(["backbones", "list", "--json"])
    assert out.exit_code == 0, out.output
    rows = {r["name"]: r for r in json.loads(out.stdout)}
    qwen = rows["qwen25vl"]
    assert qwen["checkpoint"] == "Qwen/Qwen2.5-VL-7B-Instruct" and qwen["template"] == "qwen25vl"
    assert qwen["plugin"] == "qwen25vl" and qwen["presets"] == ["test", "tiny"]
    assert qwen["tiler"] == "anyres_2x2_pool2"
    assert qwen["options"]["properties"]["trust_remote_code"]["default"] is False
    assert qwen["options"]["additionalProperties"] is False
    assert rows["internvl"]["checkpoint"] == "OpenGVLab/InternVL3_5-8B-HF"
    text = _run(["backbones", "list"])
    assert text.exit_code == 0 and "qwen25vl" in text.output and "internvl" in text.output


@pytest.mark.parametrize("name", sorted(PAPER_PARAMETERS))
def test_inspect_reports_the_published_parameter_counts(name):
    out = _run(["backbones", "inspect", name, "--json"])
    assert out.exit_code == 0, out.output
    info = json.loads(out.stdout)
    assert info["name"] == name and info["parameters"] == PAPER_PARAMETERS[name]
    assert isinstance(info["vision_tokens_per_image"], int) and isinstance(info["prompt_tokens_six_views"], int)
    assert info["prompt_tokens_six_views"] > 6 * info["vision_tokens_per_image"]


def test_inspect_token_counts_of_qwen_and_internvl():
    qwen = json.loads(_run(["backbones", "inspect", "qwen25vl", "--json"]).stdout)
    # 1600x900 within a 720-token budget (4 tiles + base of 336 px, pooled 2x2) at 28 px per token: 35 x 20
    assert qwen["vision_tokens_per_image"] == 700
    assert qwen["prompt_tokens_six_views"] == qwen["prompt_text_tokens"] + 6 * 700
    internvl = json.loads(_run(["backbones", "inspect", "internvl", "--json"]).stdout)
    # 2x2 tiles + thumbnail of 448 px, 256 tokens each after pixel shuffle; <img> and </img> around them
    assert internvl["vision_tokens_per_image"] == 1280 and internvl["placeholder_tokens_per_image"] == 1282


@pytest.mark.parametrize("args", [["backbones", "inspect", "nope"], ["backbones", "inspect", "nope", "--json"]])
def test_unknown_backbone_exits_2_with_one_line(args, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(args)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err.startswith("error: unknown backbone 'nope'; known: ") and "qwen25vl" in err and "internvl" in err


def test_missing_model_directory_fails_fast_with_exit_2(tmp_path, capsys):
    start = time.monotonic()
    with pytest.raises(SystemExit) as exc:
        cli.main(["backbones", "inspect", "qwen25vl", "--source", str(tmp_path / "missing")])
    assert exc.value.code == 2
    assert time.monotonic() - start < 5
    err = capsys.readouterr().err
    assert err == f"error: model directory not found: {tmp_path / 'missing'}\n"


def test_hub_id_offline_is_one_clear_error(capsys, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(SystemExit) as exc:
        cli.main(["backbones", "inspect", "internvl", "--source", "OpenGVLab/InternVL3_5-8B-HF"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "offline" in err and "pass a local directory" in err


def test_inspect_with_source_loads_a_saved_preset(tmp_path):
    from llavida_core.plugins import load_registry

    loaded = load_registry().backbone("qwen25vl").preset("test")
    loaded.save(tmp_path / "ckpt")
    out = _run(["backbones", "inspect", "qwen25vl", "--source", str(tmp_path / "ckpt"), "--json"])
    assert out.exit_code == 0, out.output
    info = json.loads(out.stdout)
    assert info["loaded"]["parameters"] == sum(p.numel() for p in loaded.model.parameters())
    assert info["parameters"] == PAPER_PARAMETERS["qwen25vl"]
