"""Table 5 on a GPU: real-size architectures with random weights, the paper's prompt, fixed answer lengths.

For each backbone the real architecture (the plugin's vendored config, the same as ``fixtures/hf-configs``) is
built with random weights directly on the device in bf16, and llavida's own inference engine times prefill
(to the first token) and roll-out for the cumulative modes of Table 5::

    full        six views, paper layout, reasoning answer
    direct      + direct output
    front_only  + front camera only
    kv_cache    + system layout (the constant text as a system turn), its prefix KV cache (computed once)
    compact     + compact answer serialisation (the lever the paper lacks)

Inputs are real-shaped: the appendix-B prompt of a representative sample (9 key objects) rendered with the
backbone's chat template and tokenised with the real vocabulary (``quicktok``: LLaMA-3 for LLaVA-NeXT, Qwen
for Qwen2.5-VL / InternVL; without it, ids of the right count are made up and the JSON says so), six or one
1600x900 camera images through each backbone's real image processor settings (so vision-token counts are the
real ones), and output lengths forced (min = max new tokens) to our measured gold-answer lengths.

Usage (from the repository root; llavida importable, installed or not)::

    python bench/gpu_latency.py --backbone all --device cuda --output bench-gpu.json
    python bench/gpu_latency.py --backbone qwen25vl --device cpu --tiny --lengths full=8,direct=4,compact=2

``--tiny`` shrinks every width/depth (real vocabulary and image geometry kept) for a CPU smoke run.
``--depth-fraction F`` keeps the real widths and cuts the LM's and the vision tower's layer counts to F of
theirs (e.g. 0.25), so a CPU without a GPU can still measure ratios at real width, where the linear layers
dominate as they do at full size (each layer costs the same, so a prefill ratio is the full model's)::

    python bench/gpu_latency.py --backbone qwen25vl --device cpu --depth-fraction 0.25 \
        --modes front_only,kv_cache --lengths direct=2 --repeats 2
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import platform
import re
import statistics
import sys
import time
from pathlib import Path
from types import SimpleNamespace

ROOT = Path(__file__).resolve().parents[1]

# Median gold-answer tokens on the synthetic set (`llavida bench answer-tokens`, docs/benchmarks.md), + 1 for
# the end-of-turn token a trained model emits. LLaMA-3 vocabulary for LLaVA-NeXT, Qwen's for the others.
ANSWER_TOKENS = {
    "llama3": {"full": 1086 + 1, "direct": 101 + 1, "compact": 34 + 1},
    "qwen": {"full": 1311 + 1, "direct": 117 + 1, "compact": 46 + 1},
}
QUICKTOK = {"llama3": "llama3", "qwen": "qwen3"}
MODES = {  # name: (layout, views, answer form, prefix cache)
    "full": ("paper", "all", "full", False),
    "direct": ("paper", "all", "direct", False),
    "front_only": ("paper", "front", "direct", False),
    "kv_cache": ("system", "front", "direct", True),  # as llavida_core.inference.bench.LATENCY_MODES
    "compact": ("system", "front", "compact", True),
}
IMAGE_HW = (900, 1600)
RATIOS = {  # name: (mode, mode, field) = first / second
    "kv_cache_prefill_over_front_only": ("kv_cache", "front_only", "prefill_ms"),
    "direct_rollout_over_full": ("direct", "full", "rollout_ms"),
    "front_only_prefill_over_direct": ("front_only", "direct", "prefill_ms"),
    "compact_rollout_over_kv_cache": ("compact", "kv_cache", "rollout_ms"),
    "compact_total_over_full": ("compact", "full", "total_ms"),
}


def import_llavida():
    """Import llavida from this checkout even when it is not installed (``plugins/`` as ``llavida_plugins``)."""
    sys.path.insert(0, str(ROOT))
    try:
        import llavida_plugins  # noqa: F401
    except ImportError:
        spec = importlib.util.spec_from_file_location("llavida_plugins", ROOT / "plugins" / "__init__.py",
                                                      submodule_search_locations=[str(ROOT / "plugins")])
        module = importlib.util.module_from_spec(spec)
        sys.modules["llavida_plugins"] = module
        spec.loader.exec_module(module)


@functools.cache
def registry():
    """The plugin registry (loaded once): the installed entry points, or (this checkout not installed, as on a bare GPU
    machine) the built-in plugin modules that registry.yaml lists."""
    import yaml

    from llavida_core.plugins import load_registry

    found = load_registry()
    if found.names("backbone"):
        return found
    manifest = yaml.safe_load((ROOT / "registry.yaml").read_text(encoding="utf-8"))["plugins"]
    return load_registry(load_entry_points=False, extra_plugins=[
        (importlib.import_module(p["module"]), name) for name, p in manifest.items()])


def backbone_spec(name: str):
    return registry().backbone(name)


# ---------------------------------------------------------------- config
def shrink(config: dict) -> dict:
    """Tiny widths and depths, real vocabulary and image geometry (CPU smoke runs)."""
    c = json.loads(json.dumps(config))
    t = c["text_config"]
    t.update(hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4, num_key_value_heads=2)
    if "head_dim" in t:
        t["head_dim"] = 16
    if t.get("layer_types"):
        t["layer_types"] = t["layer_types"][:2]
    if t.get("max_window_layers"):
        t["max_window_layers"] = 2
    v = c["vision_config"]
    if "mrope_section" in t.get("rope_parameters", {}):  # 3-D RoPE over head_dim 16
        t["rope_parameters"] = {**t["rope_parameters"], "mrope_section": [2, 3, 3]}
    if "depth" in v:  # Qwen2.5-VL's tower
        v.update(depth=1, hidden_size=32, intermediate_size=64, num_heads=2, out_hidden_size=64,
                 fullatt_block_indexes=[0])
    else:
        v.update(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2)
        if "head_dim" in v:
            v["head_dim"] = 16
    return c


def cut_depth(config: dict, fraction: float) -> dict:
    """Real widths, ``fraction`` of the LM's and the vision tower's layers (at least one each)."""
    c = json.loads(json.dumps(config))
    t = c["text_config"]
    n = max(1, round(t["num_hidden_layers"] * fraction))
    t["num_hidden_layers"] = n
    if t.get("layer_types"):
        t["layer_types"] = t["layer_types"][:n]
    if t.get("max_window_layers"):
        t["max_window_layers"] = min(t["max_window_layers"], n)
    v = c["vision_config"]
    key = "depth" if "depth" in v else "num_hidden_layers"
    depth = max(1, round(v[key] * fraction))
    layer = c.get("vision_feature_layer", -1)  # the LM reads this vision layer (LLaVA-NeXT: -2): keep it
    if isinstance(layer, int) and layer < 0:
        depth = max(depth, -layer)
    v[key] = depth
    if v.get("fullatt_block_indexes"):  # Qwen2.5-VL: same share of full-attention blocks, at the same spots
        step = v["fullatt_block_indexes"][0] + 1
        v["fullatt_block_indexes"] = [i for i in range(step - 1, depth, step)] or [depth - 1]
    return c


def build_model(spec, config: dict, device, dtype):
    import torch

    cls = spec.model_class()
    # the model class's own config class (LLaVA-NeXT's pooled variant adds its pooling stride)
    cfg = cls.config_class(**{k: v for k, v in config.items() if k != "model_type"})
    previous = torch.get_default_dtype()
    torch.set_default_dtype(dtype)  # random init directly in bf16 on the device: no fp32 copy of 8 B weights
    try:
        with torch.device(device):
            model = cls(cfg)
    finally:
        torch.set_default_dtype(previous)
    return model.eval()


# ---------------------------------------------------------------- images
def image_inputs(spec, config: dict, n_images: int) -> tuple[dict, list[int], tuple[str, str]]:
    """``(model kwargs, vision tokens per image, wrapper texts)`` for ``n_images`` 1600x900 images, through
    the backbone's real image-processor settings (``HFBackbone.real_image_inputs``)."""
    import numpy as np
    from PIL import Image

    rng = np.random.default_rng(0)
    images = [Image.fromarray((rng.random((*IMAGE_HW, 3)) * 255).astype("uint8")) for _ in range(n_images)]
    return spec.real_image_inputs(config, images, spec.options())


# ---------------------------------------------------------------- prompt
def sample_record() -> dict:
    """A representative sample: 9 key objects (the synthetic set's typical count), 2 s history."""
    import numpy as np

    rng = np.random.default_rng(7)
    classes = ["car", "pedestrian", "traffic_cone", "bicycle", "truck", "pedestrian", "car", "barrier", "motorcycle"]
    objects = [{"cls": c, "position": rng.uniform(-30, 30, 2).round(2).tolist(),
                "velocity": rng.uniform(-5, 5, 2).round(2).tolist(), "history": [], "history_mask": []}
               for c in classes]
    return {"ego": {"speed_mps": 9.58, "acceleration_mps2": 0.12, "yaw_rate_radps": 0.01, "mission_goal": "FORWARD"},
            "ego_history": [[0.0, -19.1], [0.0, -14.3], [0.0, -9.6], [0.0, -4.8]], "ego_history_mask": [1, 1, 1, 1],
            "objects": objects}


class Ids:
    """Rendered chat text -> ids with the real vocabulary (quicktok), image placeholders expanded."""

    def __init__(self, vocab: str, config: dict):
        self.exact = True
        try:
            import quicktok

            self.enc = quicktok.get_encoding(QUICKTOK[vocab])
        except ImportError:
            self.enc, self.exact = None, False
        self.image_id = config.get("image_token_id", config.get("image_token_index"))
        self.vocab_size = config["text_config"]["vocab_size"]

    def text(self, s: str) -> list[int]:
        if not s:
            return []
        if self.enc is None:  # no real vocabulary: ~4 characters a token, ids made up
            return [1000 + (i % 5000) for i in range(max(1, len(s) // 4))]
        out = []
        for piece in re.split(r"(<\|[a-z_]+\|>)", s):
            if not piece:
                continue
            if piece in self.enc.special_tokens_set:
                out.append(self.enc.encode_single_token(piece))
            else:
                out.extend(self.enc.encode_ordinary(piece))
        return [t if t < self.vocab_size else 0 for t in out]


def encode_prompt(spec, ids: Ids, messages: list[dict], counts: list[int], wrappers: tuple[str, str], prefix: str):
    """input ids of the rendered prompt: each image placeholder -> wrappers + ``counts[i]`` image tokens."""
    import torch

    rendered = spec.chat_template.render(messages, add_generation_prompt=True) + prefix
    parts = rendered.split(spec.image_token)
    assert len(parts) == len(counts) + 1, (len(parts), len(counts))
    seq, types = [], []
    for i, part in enumerate(parts):
        t = ids.text(part)
        seq += t
        types += [0] * len(t)
        if i < len(counts):
            pre, post = ids.text(wrappers[0]), ids.text(wrappers[1])
            seq += pre + [ids.image_id] * counts[i] + post
            types += [0] * len(pre) + [1] * counts[i] + [0] * len(post)
    inputs = {"input_ids": torch.tensor([seq]), "attention_mask": torch.ones(1, len(seq), dtype=torch.long)}
    if spec.token_type_ids:
        inputs["mm_token_type_ids"] = torch.tensor([types])
    return inputs


class Shim:
    """What llavida's engine needs of a loaded backbone, for a bare model (no tokenizer files)."""

    def __init__(self, model, spec):
        from llavida_core.backbones import encoding

        self.model, self.spec, self._encoding = model, spec, encoding
        self.image_token = spec.image_token
        self.tokenizer = SimpleNamespace(pad_token_id=0, eos_token_id=None)

    def collate(self, items, *, padding_side="left"):
        return self._encoding.collate(items, pad_token_id=0, padding_side=padding_side)

    def positions(self):  # the backbone's own scheme (its loaded class's method reads only .model)
        return self.spec.loaded_class.positions(self)


# ---------------------------------------------------------------- timing
def run_backbone(name: str, args, device, dtype) -> dict:
    import torch

    from llavida_core.answer import COMPACT_HEADER, DIRECT_TRIGGER
    from llavida_core.backbone import Encoded
    from llavida_core.modelio.engine import PrefixCache, generate
    from llavida_core.prompts import PromptOptions, prompt_messages

    spec = backbone_spec(name)
    config = spec.real_config()
    if args.tiny:
        config = shrink(config)
    elif args.depth_fraction < 1:
        config = cut_depth(config, args.depth_fraction)
    t0 = time.perf_counter()
    model = build_model(spec, config, device, dtype)
    build_s = time.perf_counter() - t0
    shim = Shim(model, spec)
    vocab = spec.vocabulary
    lengths = {**ANSWER_TOKENS[vocab], **args.lengths}
    ids = Ids(vocab, config)
    record = sample_record()
    vision = {}
    for views, n in (("all", 6), ("front", 1)):
        vision[views] = image_inputs(spec, config, n)
    out = {}
    for mode in args.modes or MODES:  # in the order given: a rerun in another order shows warm-up effects
        layout, views, answer, cached = MODES[mode]
        kwargs, counts, wrappers = vision[views]
        messages = prompt_messages(record, PromptOptions(layout=layout, views=views))
        prefix = {"full": "", "direct": DIRECT_TRIGGER, "compact": COMPACT_HEADER}[answer]
        inputs = encode_prompt(spec, ids, messages, counts, wrappers, prefix)
        inputs.update({k: (v.to(dtype) if v.is_floating_point() else v) for k, v in kwargs.items()})
        item = Encoded(inputs=inputs)
        n_out = int(lengths[answer])
        cache = PrefixCache(shim) if cached else None
        for _ in range(args.warmup):
            generate(shim, [item], max_new_tokens=min(n_out, 8), min_new_tokens=min(n_out, 8), prefix_cache=cache)
        runs = [generate(shim, [item], max_new_tokens=n_out, min_new_tokens=n_out, prefix_cache=cache)
                for _ in range(args.repeats)]
        med = statistics.median
        out[mode] = {"prefill_ms": round(med(r.prefill_ms for r in runs), 2),
                     "rollout_ms": round(med(r.rollout_ms for r in runs), 2),
                     "total_ms": round(med(r.prefill_ms + r.rollout_ms for r in runs), 2),
                     "prompt_tokens": runs[0].prompt_tokens[0], "output_tokens": runs[0].lengths[0],
                     "cached_prefix_tokens": runs[0].prefix_tokens, "vision_tokens": sum(counts)}
        print(f"{name} {mode}: {out[mode]}", file=sys.stderr, flush=True)
    peak = torch.cuda.max_memory_allocated(device) / 2 ** 30 if device.type == "cuda" else None
    del model, shim
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
    ratios = {}
    for key, (a, b, field) in RATIOS.items():
        if a in out and b in out:
            ratios[key] = round(out[a][field] / out[b][field], 3)
    layers = {"text_layers": config["text_config"]["num_hidden_layers"],
              "vision_layers": config["vision_config"].get("depth", config["vision_config"].get("num_hidden_layers"))}
    return {"modes": out, "ratios": ratios, "output_lengths": lengths, "vocabulary": vocab, **layers,
            "depth_fraction": 1.0 if args.tiny else args.depth_fraction,
            "text_ids": "real vocabulary (quicktok)" if ids.exact else "made up (~4 chars/token; quicktok missing)",
            "build_s": round(build_s, 1), "peak_memory_gib": None if peak is None else round(peak, 2),
            "tiny": bool(args.tiny)}


def parse_lengths(text: str | None) -> dict:
    out = {}
    for item in (text or "").split(","):
        if item.strip():
            key, _, value = item.partition("=")
            if key not in ("full", "direct", "compact") or not value.isdigit():
                raise SystemExit(f"--lengths expects full=N,direct=N,compact=N, got {item!r}")
            out[key] = int(value)
    return out


def parse_modes(text: str) -> list[str]:
    modes = [m.strip() for m in text.split(",") if m.strip()]
    unknown = [m for m in modes if m not in MODES]
    if unknown or not modes:
        raise SystemExit(f"--modes expects names from {','.join(MODES)}, got {text!r}")
    return modes


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backbone", default="all", help="qwen25vl | internvl | llava_next | all")
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--dtype", default="bfloat16")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--lengths", type=parse_lengths, default={}, help="override output lengths: full=N,...")
    parser.add_argument("--tiny", action="store_true", help="tiny widths/depths (CPU smoke run)")
    parser.add_argument("--depth-fraction", type=float, default=1.0,
                        help="real widths, this fraction of the layers (CPU runs at real width)")
    parser.add_argument("--modes", type=parse_modes, default=None, help=f"subset of {','.join(MODES)}, run in this order")
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args(argv)

    import_llavida()
    import torch
    import transformers

    device = torch.device(args.device)
    dtype = getattr(torch, args.dtype)
    names = registry().names("backbone") if args.backbone == "all" else args.backbone.split(",")
    env = {"torch": torch.__version__, "transformers": transformers.__version__, "python": platform.python_version(),
           "device": str(device), "dtype": args.dtype,
           "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
           "cuda": torch.version.cuda, "command": " ".join(["python", "bench/gpu_latency.py", *(argv or sys.argv[1:])])}
    result = {"environment": env, "backbones": {}, "paper_table5_a100_ms": {
        "full": [643, 1780, 2423], "direct": [643, 535, 1178], "front_only": [362, 535, 897], "kv_cache": [239, 535, 776]}}
    with torch.inference_mode():
        for name in names:
            result["backbones"][name] = run_backbone(name, args, device, dtype)
            if args.output:  # after each backbone, so a time-out still leaves what was measured
                args.output.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
