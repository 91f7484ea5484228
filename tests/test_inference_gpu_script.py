"""bench/gpu_latency.py runs end to end on the CPU with tiny widths (real vocabulary and image geometry)."""

from __future__ import annotations

import importlib.util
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
