"""bench/gpu_latency.py runs end to end on the CPU with tiny widths (real vocabulary and image geometry)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "bench" / "gpu_latency.py"


def test_gpu_latency_script_cpu_smoke(tmp_path):
    spec = importlib.util.spec_from_file_location("gpu_latency", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "gpu.json"
    res = module.main(["--backbone", "qwen25vl", "--device", "cpu", "--dtype", "float32", "--tiny", "--repeats", "1",
                       "--warmup", "0", "--lengths", "full=4,direct=2,compact=2", "--output", str(out)])
    assert out.is_file()
    modes = res["backbones"]["qwen25vl"]["modes"]
    assert list(modes) == ["full", "direct", "front_only", "kv_cache", "compact"]
    assert modes["full"]["vision_tokens"] == 6 * modes["front_only"]["vision_tokens"] == 6 * 700  # 1600x900 each
    assert modes["full"]["output_tokens"] == 4 and modes["direct"]["output_tokens"] == 2
    assert modes["kv_cache"]["cached_prefix_tokens"] > 300 and modes["front_only"]["cached_prefix_tokens"] == 0


def test_cut_depth_keeps_widths_and_the_share_of_full_attention_blocks():
    spec = importlib.util.spec_from_file_location("gpu_latency", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.import_llavida()
    for name in ("qwen25vl", "internvl", "llava_next"):
        real = module.backbone_spec(name).real_config()
        cut = module.cut_depth(real, 0.25)
        assert cut["text_config"]["hidden_size"] == real["text_config"]["hidden_size"]
        assert cut["text_config"]["num_hidden_layers"] == round(real["text_config"]["num_hidden_layers"] / 4)
        key = "depth" if "depth" in real["vision_config"] else "num_hidden_layers"
        assert cut["vision_config"][key] == round(real["vision_config"][key] / 4)
        assert real["text_config"]["num_hidden_layers"] > cut["text_config"]["num_hidden_layers"]  # a copy
    qwen = module.cut_depth(module.backbone_spec("qwen25vl").real_config(), 0.25)
    assert qwen["vision_config"]["fullatt_block_indexes"] == [7]  # 1 in 8 as in [7, 15, 23, 31] of 32


def test_real_image_inputs_match_the_counted_vision_tokens_for_every_backbone():
    """The benchmark's image path is each plugin's ``real_image_inputs`` (no branching on backbone names)."""
    spec = importlib.util.spec_from_file_location("gpu_latency", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.import_llavida()
    names = module.registry().names("backbone")
    assert names == ["internvl", "llava_next", "qwen25vl"]
    for name in names:
        backbone = module.backbone_spec(name)
        config = backbone.real_config()
        kwargs, counts, wrappers = module.image_inputs(backbone, config, 2)
        per_image = backbone.vision_tokens(config, module.IMAGE_HW, backbone.options())["vision_tokens"]
        assert counts == [per_image] * 2 and kwargs["pixel_values"].shape[0] > 0
        assert len(wrappers) == 2 and backbone.vocabulary in module.ANSWER_TOKENS


def test_modes_run_in_the_given_order_and_llava_next_caches_its_system_turn(tmp_path):
    spec = importlib.util.spec_from_file_location("gpu_latency", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    res = module.main(["--backbone", "llava_next", "--device", "cpu", "--dtype", "float32", "--tiny", "--repeats",
                       "1", "--warmup", "0", "--lengths", "direct=2", "--modes", "kv_cache,front_only"])
    modes = res["backbones"]["llava_next"]["modes"]
    assert list(modes) == ["kv_cache", "front_only"]
    # the system layout keeps the constant text ahead of LLaVA-NeXT's images (schema_first: a 5-token header)
    assert modes["kv_cache"]["cached_prefix_tokens"] > 300 and modes["front_only"]["cached_prefix_tokens"] == 0


def test_gpu_acceptance_script_cpu_smoke(tmp_path):
    """bench/gpu_acceptance.py at tiny widths: every section runs and reports its numbers."""
    spec = importlib.util.spec_from_file_location("gpu_acceptance", SCRIPT.parent / "gpu_acceptance.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "acceptance.json"
    # the front view only: six views' logits over the real 152 k vocabulary took 13 GB of CI memory
    res = module.main(["--device", "cpu", "--dtype", "float32", "--tiny", "--steps", "1", "--answer-tokens", "8",
                       "--k", "4", "--sample-tokens", "3", "--views", "front", "--output", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(res))
    for section in ("sft_lora", "sft_full_gc"):
        assert res[section]["step_s"] > 0 and res[section]["vision_tokens"] == 700
        assert res[section]["tokens_per_step"] > res[section]["vision_tokens"]
    assert res["sft_lora"]["trainable_parameters"] < res["sft_full_gc"]["trainable_parameters"]
    assert res["tpo_sampling"]["k"] == 4 and res["tpo_sampling"]["answer_tokens_per_s"] > 0
    assert set(res["latency"]["modes"]) == {"full", "direct", "front_only", "kv_cache", "compact"}
