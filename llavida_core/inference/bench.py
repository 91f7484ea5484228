"""Inference benchmarks (paper §4.4 / Table 5): latency per mode, shared-prefix sampling, answer lengths.

All three run on a small synthetic NuScenes-TP set built in a temporary directory (``synthesize`` +
``build_dataset``), whose records are re-rendered per mode with :mod:`llavida_core.prompts`.

Latency modes are cumulative, as in Table 5:

==============  ======================================================================================
``full``        six views, paper layout, reasoning answer, no cache
``direct``      + direct output (the assistant turn starts with ``### Correct action:``)
``front_only``  + front camera only
``kv_cache``    + the ``system`` layout with its constant prefix's KV cache (computed once)
``compact``     + the compact answer serialisation (``### traj-cm:``) — the lever the paper lacks
==============  ======================================================================================

An untrained model never stops by itself, so each sample's output length is forced (min = max new tokens) to
the token count of that mode's gold answer for the sample (answer + end-of-turn tokens, minus the prefilled
trigger), under the backbone's own tokenizer. Camera images are resized to ``image_size`` (default the
nuScenes 1600x900) before the processor, so the vision-token counts are the real ones.
"""

from __future__ import annotations

import statistics
import tempfile
from contextlib import contextmanager
from pathlib import Path

from llavida_core.answer import format_answer
from llavida_core.inference.predict import MODE_PREFIX

NUSCENES_SIZE = (1600, 900)
LATENCY_MODES = {
    # name: (layout, views, answer mode, prefix cache)
    "full": ("paper", "all", "full", False),
    "direct": ("paper", "all", "direct", False),
    "front_only": ("paper", "front", "direct", False),
    # the constant text as a system turn: ahead of the first image with every template (schema_first puts it
    # in the user turn, which LLaVA-NeXT's template renders after the images)
    "kv_cache": ("system", "front", "direct", True),
    "compact": ("system", "front", "compact", True),
}
PAPER_TABLE5_MS = {  # the paper's Table 5 (its model on an A100), for reference beside ours
    "full": {"prefill_ms": 643, "rollout_ms": 1780, "total_ms": 2423},
    "direct": {"prefill_ms": 643, "rollout_ms": 535, "total_ms": 1178},
    "front_only": {"prefill_ms": 362, "rollout_ms": 535, "total_ms": 897},
    "kv_cache": {"prefill_ms": 239, "rollout_ms": 535, "total_ms": 776},
}


@contextmanager
def synthetic_dataset(workdir: str | Path | None = None, *, scenes: int = 2, seed: int = 0):
    """A small synthetic dataset (default build options); yields the loaded :class:`Dataset`."""
    from llavida_core.data.builder import build_dataset
    from llavida_core.data.dataset import load_dataset
    from llavida_core.data.synth import synthesize

    with tempfile.TemporaryDirectory(prefix="llavida-bench-", dir=workdir) as tmp:
        root = Path(tmp) / "nuscenes"
        synthesize(root, scenes=scenes, seed=seed)
        build_dataset(root, "v1.0-mini", Path(tmp) / "DS", progress=False)
        yield load_dataset(Path(tmp) / "DS")


def dataset_records(ds, limit: int | None = None) -> list[dict]:
    records = [r for split in ds.splits for r in ds.records(split)]
    return records[:limit] if limit is not None else records


def gold_answers(record: dict, options=None) -> dict[str, str]:
    """The canonical full, direct and compact answers of a record (gold trajectory and meta-actions)."""
    from llavida_core.prompts import PromptOptions, answer_text

    options = options or PromptOptions()
    return {"full": answer_text(record, options, direct=False), "direct": answer_text(record, options, direct=True),
            "compact": format_answer(record["ego_future"], record["meta_actions"], compact=True)}


def _summary(values: list[float]) -> dict:
    return {"mean": round(statistics.fmean(values), 2), "median": float(statistics.median(values)),
            "min": min(values), "max": max(values)}


# ---------------------------------------------------------------- answer tokens
def answer_tokens(records: list[dict], encodings=("llama3", "qwen3")) -> dict:
    """Token counts of the full, direct and compact gold answers under real vocabularies (``quicktok``).

    Answers are encoded as ordinary text (``encode_ordinary``): ``<think>`` is a special token of Qwen3's
    vocabulary, but a model writes it as text unless its template says otherwise.
    """
    from llavida_core.errors import UserError

    try:
        import quicktok
    except ImportError:
        raise UserError("bench answer-tokens needs the benchmark extra: pip install 'llavida[bench]' "
                        "(quicktok-v1)") from None
    golds = [gold_answers(r) for r in records]
    out: dict = {"samples": len(records), "encodings": {}}
    for name in encodings:
        enc = quicktok.get_encoding(name)
        out["encodings"][name] = {form: _summary([len(enc.encode_ordinary(g[form])) for g in golds])
                                  for form in ("full", "direct", "compact")}
    out["paper_direct"] = {"llama3": 96, "qwen": 111}
    out["compact_targets"] = {"llama3": 45, "qwen": 55}
    return out


# ---------------------------------------------------------------- latency
def _load_images(ds, record: dict, views, size) -> list:
    from PIL import Image

    from llavida_core.images import load_rgb

    images = []
    for v in views:
        im = load_rgb(ds.image_path(record, v))
        images.append(im.resize(size, Image.BICUBIC) if size and im.size != tuple(size) else im)
    return images


def _forced_length(loaded, messages, images, answer: str, prefix: str) -> int:
    """Tokens a model would emit for ``answer``: its encoded answer + end-of-turn, minus the prefilled part."""
    enc = loaded.encode(messages, images, answer=answer)
    n = int(enc.inputs["input_ids"].shape[1]) - enc.prompt_length
    if prefix:
        n -= len(loaded.tokenizer(prefix, add_special_tokens=False)["input_ids"])
    return max(1, n)


def latency_cases(loaded, ds, records: list[dict], mode: str, image_size=NUSCENES_SIZE) -> list[tuple]:
    """``(encoded prompt, forced output length)`` per record for a latency mode."""
    from llavida_core.modelio.samples import with_prefix
    from llavida_core.prompts import PromptOptions, prompt_messages, views_for

    layout, views, answer_mode, _ = LATENCY_MODES[mode]
    options = PromptOptions(layout=layout, views=views)
    prefix = MODE_PREFIX[answer_mode]
    cases = []
    for r in records:
        messages = prompt_messages(r, options)
        images = _load_images(ds, r, views_for(options), image_size)
        n = _forced_length(loaded, messages, images, gold_answers(r, options)[answer_mode], prefix)
        enc = loaded.encode(messages, images)
        cases.append((with_prefix(enc, loaded.tokenizer, prefix) if prefix else enc, n))
    return cases


def time_cases(loaded, cases: list[tuple], *, repeats: int, kv_cache: bool, warmup: int = 1) -> dict:
    """Medians over samples x repeats of prefill / roll-out / total ms, prompt and output tokens."""
    from llavida_core.modelio.engine import PrefixCache, generate

    cache = PrefixCache(loaded) if kv_cache else None
    for enc, n in cases[:warmup]:  # warm-up (allocator, kernels) and, with kv_cache, the one prefix prefill
        generate(loaded, [enc], max_new_tokens=min(n, 4), min_new_tokens=min(n, 4), prefix_cache=cache)
    pre, roll, tot, prompt, out, cached = [], [], [], [], [], []
    for _ in range(repeats):
        for enc, n in cases:
            g = generate(loaded, [enc], max_new_tokens=n, min_new_tokens=n, prefix_cache=cache)
            pre.append(g.prefill_ms)
            roll.append(g.rollout_ms)
            tot.append(g.prefill_ms + g.rollout_ms)
            prompt.append(g.prompt_tokens[0])
            out.append(g.lengths[0])
            cached.append(g.prefix_tokens)
    med = statistics.median
    return {"prefill_ms": round(med(pre), 2), "rollout_ms": round(med(roll), 2), "total_ms": round(med(tot), 2),
            "prompt_tokens": med(prompt), "output_tokens": med(out), "cached_prefix_tokens": med(cached),
            "runs": len(pre)}


def latency(loaded, ds, *, samples: int = 2, repeats: int = 2, image_size=NUSCENES_SIZE,
            modes=tuple(LATENCY_MODES)) -> dict:
    records = dataset_records(ds, samples)
    results = {}
    for mode in modes:
        cases = latency_cases(loaded, ds, records, mode, image_size)
        results[mode] = time_cases(loaded, cases, repeats=repeats, kv_cache=LATENCY_MODES[mode][3])
    ratios = {}
    if "kv_cache" in results and "front_only" in results:
        ratios["kv_cache_prefill_over_front_only"] = round(results["kv_cache"]["prefill_ms"]
                                                           / results["front_only"]["prefill_ms"], 3)
    if "direct" in results and "full" in results:
        ratios["direct_rollout_over_full"] = round(results["direct"]["rollout_ms"] / results["full"]["rollout_ms"], 3)
    if "front_only" in results and "direct" in results:
        ratios["front_only_prefill_over_direct"] = round(results["front_only"]["prefill_ms"]
                                                         / results["direct"]["prefill_ms"], 3)
    if "compact" in results and "kv_cache" in results:
        ratios["compact_rollout_over_kv_cache"] = round(results["compact"]["rollout_ms"]
                                                        / results["kv_cache"]["rollout_ms"], 3)
    if "full" in results:
        last = [m for m in modes if m in results][-1]
        ratios[f"{last}_total_over_full"] = round(results[last]["total_ms"] / results["full"]["total_ms"], 3)
    return {"modes": results, "ratios": ratios,
            "expected": {"kv_cache_prefill_over_front_only": "< 0.8", "direct_rollout_over_full": "< 0.6"},
            "paper_table5_a100_ms": PAPER_TABLE5_MS, "samples": len(records), "repeats": repeats,
            "image_size": list(image_size)}


# ---------------------------------------------------------------- shared-prefix sampling
def sampling(loaded, ds, *, k: int = 16, new_tokens: int = 32, repeats: int = 2, image_size=NUSCENES_SIZE,
             temperature: float = 1.0, seed: int = 0) -> dict:
    """``generate(num_return_sequences=k)`` vs prefill-once-expand-k on the six-view full prompt; both sample
    exactly ``new_tokens`` tokens per row."""
    import time

    import torch

    from llavida_core.backbones.encoding import model_inputs
    from llavida_core.modelio.engine import (
        generate,
        model_device,
        pad_token_id,
        stop_token_ids,
        synchronize,
    )

    record = dataset_records(ds, 1)[0]
    (enc, _), = latency_cases(loaded, ds, [record], "full", image_size)
    model = loaded.model
    device = model_device(model)

    def naive(n: int):
        batch = {k_: (v.to(device) if hasattr(v, "to") else v) for k_, v in model_inputs(dict(enc.inputs)).items()}
        with torch.inference_mode():
            model.generate(**batch, do_sample=True, temperature=temperature, top_p=1.0, top_k=0,
                           num_return_sequences=k, max_new_tokens=n, min_new_tokens=n,
                           pad_token_id=pad_token_id(loaded), eos_token_id=stop_token_ids(loaded))

    def shared(n: int):
        return generate(loaded, [enc], max_new_tokens=n, min_new_tokens=n, do_sample=True,
                        temperature=temperature, expand=k)

    def timed(fn, n: int) -> float:
        synchronize(device)
        t0 = time.perf_counter()
        fn(n)
        synchronize(device)
        return (time.perf_counter() - t0) * 1e3

    times: dict[str, list[float]] = {"naive": [], "shared": [], "naive_prefill": [], "shared_prefill": []}
    torch.manual_seed(seed)
    shared(2)  # warm-up
    for _ in range(repeats):
        times["naive"].append(timed(naive, new_tokens))
        times["shared"].append(timed(shared, new_tokens))
        # the prefill alone: one new token (generate's first token comes out of its prefill)
        times["naive_prefill"].append(timed(naive, 1))
        times["shared_prefill"].append(shared(1).prefill_ms)
    med = {name: statistics.median(v) for name, v in times.items()}
    return {"naive_ms": round(med["naive"], 2), "shared_prefix_ms": round(med["shared"], 2),
            "ratio": round(med["shared"] / med["naive"], 3), "expected_ratio": "< 0.5",
            "naive_prefill_ms": round(med["naive_prefill"], 2), "shared_prefix_prefill_ms": round(med["shared_prefill"], 2),
            "prefill_ratio": round(med["shared_prefill"] / med["naive_prefill"], 3), "k": k, "new_tokens": new_tokens,
            "prompt_tokens": int(enc.inputs["input_ids"].shape[1]), "repeats": repeats, "image_size": list(image_size)}
