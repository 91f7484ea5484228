"""GPU acceptance: the real-size Qwen2.5-VL-7B (random weights) through SFT steps, TPO sampling and Table 5.

One command on one 80 GB GPU (about 10 minutes), everything real-shaped: the paper's prompt with six
1600x900 camera images through the backbone's own image processor settings, the direct answer's length.

    sft_lora      LoRA on the language model (llavida's target), AdamW: step time, tokens/s, peak memory
    sft_full_gc   full fine-tune with gradient (activation) checkpointing, non-reentrant, AdamW on bf16
                  weights: the setting `gradient_checkpointing: auto` picks on CUDA
    tpo_sampling  K = 16 answers at tau 1.5 from one prompt with llavida's shared-prefix sampler: tokens/s
    latency       the Table 5 rows (bench/gpu_latency.py, same device and dtype)

Usage (from the repository root)::

    python bench/gpu_acceptance.py --output bench-acceptance.json            # GPU: the whole thing
    python bench/gpu_acceptance.py --device cpu --dtype float32 --tiny --views front  # CPU smoke run (CI)

A section that runs out of memory is recorded as ``{"error": "out of memory"}`` and the next one runs.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def latency_module():
    spec = importlib.util.spec_from_file_location("gpu_latency", ROOT / "bench" / "gpu_latency.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def real_inputs(lat, spec, config, answer_tokens: int, dtype, device, views: str = "all"):
    """A real-shaped SFT sample: the six-view prompt (``views="front"``: the front view only) +
    ``answer_tokens`` answer ids, prompt labels masked."""
    import torch

    from llavida_core.prompts import PromptOptions, prompt_messages

    ids = lat.Ids(spec.vocabulary, config)
    kwargs, counts, wrappers = lat.image_inputs(spec, config, 6 if views == "all" else 1)
    messages = prompt_messages(lat.sample_record(), PromptOptions(layout="paper", views=views))
    inputs = lat.encode_prompt(spec, ids, messages, counts, wrappers, "")
    prompt_len = inputs["input_ids"].shape[1]
    answer = torch.tensor([[1000 + i % 5000 for i in range(answer_tokens)]], dtype=torch.long)
    inputs["input_ids"] = torch.cat([inputs["input_ids"], answer], dim=1)
    inputs["attention_mask"] = torch.ones_like(inputs["input_ids"])
    if "mm_token_type_ids" in inputs:
        inputs["mm_token_type_ids"] = torch.cat([inputs["mm_token_type_ids"], torch.zeros_like(answer)], dim=1)
    labels = inputs["input_ids"].clone()
    labels[:, :prompt_len] = -100
    inputs.update({k: (v.to(dtype) if v.is_floating_point() else v) for k, v in kwargs.items()})
    return {k: v.to(device) for k, v in inputs.items()}, labels.to(device), sum(counts)


def _sync(device):
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_gib(device):
    import torch

    return round(torch.cuda.max_memory_allocated(device) / 2**30, 2) if device.type == "cuda" else None


def _reset(device):
    import gc

    import torch

    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def sft_steps(lat, spec, config, name, args, device, dtype, *, lora: bool) -> dict:
    """``args.steps`` optimizer steps (after one warm-up step) of llavida's span-weighted loss."""
    import torch

    from llavida_core.training.loss import weighted_loss

    model = lat.build_model(spec, config, device, dtype)
    model.train()
    if lora:
        from peft import LoraConfig, get_peft_model

        model = get_peft_model(model, LoraConfig(r=16, lora_alpha=32, lora_dropout=0.05,
                                                 target_modules=spec.module_keys.lora_target))
    else:
        model.activation_checkpointing_enable(activation_checkpointing_kwargs={"use_reentrant": False})
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=1e-6)
    inputs, labels, vision = real_inputs(lat, spec, config, args.answer_tokens, dtype, device, args.views)
    weights = (labels != -100).float()
    times = []
    for step in range(args.steps + 1):
        _sync(device)
        t0 = time.perf_counter()
        out = model(**inputs)
        loss = weighted_loss(out.logits, labels, weights)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        _sync(device)
        if step:  # the first step warms up kernels and allocates the optimizer state
            times.append(time.perf_counter() - t0)
    tokens = int(inputs["input_ids"].shape[1])
    result = {"step_s": round(sum(times) / len(times), 3), "tokens_per_step": tokens, "vision_tokens": vision,
              "tokens_per_s": round(tokens / (sum(times) / len(times)), 1), "peak_memory_gib": _peak_gib(device),
              "trainable_parameters": sum(p.numel() for p in params), "loss": float(loss.detach())}
    del model, optimizer, out, loss
    _reset(device)
    return result


def tpo_sampling(lat, spec, config, name, args, device, dtype) -> dict:
    """K answers at tau 1.5 from one six-view prompt, prefill once and expanded K ways."""
    import torch

    from llavida_core.backbone import Encoded
    from llavida_core.modelio.engine import generate

    model = lat.build_model(spec, config, device, dtype)
    shim = lat.Shim(model, spec)
    inputs, _, vision = real_inputs(lat, spec, config, 0, dtype, device, args.views)
    item = Encoded(inputs={k: v.cpu() for k, v in inputs.items()})
    n = args.sample_tokens
    with torch.inference_mode():
        generate(shim, [item], max_new_tokens=4, min_new_tokens=4, do_sample=True, temperature=1.5, expand=args.k)
        _sync(device)
        t0 = time.perf_counter()
        run = generate(shim, [item], max_new_tokens=n, min_new_tokens=n, do_sample=True, temperature=1.5,
                       expand=args.k)
        _sync(device)
    seconds = time.perf_counter() - t0
    result = {"k": args.k, "tokens_per_answer": n, "seconds": round(seconds, 3), "prompt_tokens": run.prompt_tokens[0],
              "vision_tokens": vision, "answer_tokens_per_s": round(args.k * n / seconds, 1),
              "prefill_ms": round(run.prefill_ms, 1), "peak_memory_gib": _peak_gib(device)}
    del model, shim
    _reset(device)
    return result


def guarded(fn, *a, **kw) -> dict:
    """Run one section; an out-of-memory error is recorded and the script goes on."""
    import torch

    try:
        return fn(*a, **kw)
    except torch.OutOfMemoryError:
        return {"error": "out of memory"}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--dtype", default="bfloat16")
    parser.add_argument("--tiny", action="store_true", help="tiny widths/depths (CPU smoke run)")
    parser.add_argument("--depth-fraction", type=float, default=1.0, help="real widths, this fraction of the layers")
    parser.add_argument("--steps", type=int, default=3, help="measured SFT steps per setting")
    parser.add_argument("--answer-tokens", type=int, default=118, help="the direct answer's Qwen tokens")
    parser.add_argument("--k", type=int, default=16)
    parser.add_argument("--views", choices=("all", "front"), default="all",
                        help="SFT and sampling prompts: six views (the paper's) or the front one (the CPU smoke run: "
                             "with the real vocabulary, six views' logits alone take ~13 GB in float32)")
    parser.add_argument("--sample-tokens", type=int, default=118)
    parser.add_argument("--sections", default="sft_lora,sft_full_gc,tpo_sampling,latency")
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args(argv)

    lat = latency_module()
    lat.import_llavida()
    import torch
    import transformers

    device, dtype = torch.device(args.device), getattr(torch, args.dtype)
    name = "qwen25vl"
    spec = lat.backbone_spec(name)
    config = spec.real_config()
    if args.tiny:
        config = lat.shrink(config)
    elif args.depth_fraction < 1:
        config = lat.cut_depth(config, args.depth_fraction)
    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    result = {"environment": {"torch": torch.__version__, "transformers": transformers.__version__,
                              "device": str(device), "dtype": args.dtype, "tiny": args.tiny,
                              "depth_fraction": args.depth_fraction,
                              "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
                              "command": " ".join(["python", "bench/gpu_acceptance.py", *(argv or sys.argv[1:])])},
              "backbone": name, "text_layers": config["text_config"]["num_hidden_layers"]}

    def save():
        if args.output:  # after each section: a time-out still leaves what was measured
            args.output.write_text(json.dumps(result, indent=1) + "\n")

    for section in sections:
        if section == "sft_lora":
            result[section] = guarded(sft_steps, lat, spec, config, name, args, device, dtype, lora=True)
        elif section == "sft_full_gc":
            result[section] = guarded(sft_steps, lat, spec, config, name, args, device, dtype, lora=False)
        elif section == "tpo_sampling":
            result[section] = guarded(tpo_sampling, lat, spec, config, name, args, device, dtype)
        elif section == "latency":
            extra = ["--tiny"] if args.tiny else ["--depth-fraction", str(args.depth_fraction)]
            lat_args = ["--backbone", name, "--device", args.device, "--dtype", args.dtype, "--repeats", "1",
                        "--warmup", "0" if args.tiny else "1", *extra]
            if args.tiny:
                lat_args += ["--lengths", "full=4,direct=2,compact=2"]
            result[section] = lat.main(lat_args)["backbones"][name]
        else:
            raise SystemExit(f"unknown section {section!r}")
        print(f"{section}: {json.dumps(result[section])[:300]}", file=sys.stderr, flush=True)
        save()
    return result


if __name__ == "__main__":
    main()
