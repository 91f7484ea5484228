"""`llavida bench latency | sampling | answer-tokens` on the test preset (structure and the levers' effects
that do not depend on timing noise: token counts, cached prefix, forced output lengths)."""

from __future__ import annotations

import json

import pytest


@pytest.fixture(scope="module")
def bench_ds():
    from llavida_core.inference.bench import synthetic_dataset

    with synthetic_dataset(scenes=1) as ds:
        yield ds


@pytest.fixture(scope="module")
def qwen_test():
    from llavida_core.plugins import load_registry

    return load_registry().backbone("qwen25vl").preset("test")


def test_latency_cases_follow_table5(bench_ds, qwen_test):
    """Prompts and forced output lengths per mode (no timing): the gold answers' token counts."""
    import numpy as np

    from llavida_core.inference.bench import LATENCY_MODES, dataset_records, latency_cases

    records = dataset_records(bench_ds, 2)
    cases = {m: latency_cases(qwen_test, bench_ds, records, m, (448, 252)) for m in LATENCY_MODES}
    prompt = {m: np.median([c[0].inputs["input_ids"].shape[1] for c in v]) for m, v in cases.items()}
    out = {m: np.median([c[1] for c in v]) for m, v in cases.items()}
    assert out["direct"] < 0.3 * out["full"] and out["compact"] < 0.6 * out["kv_cache"]
    assert out["kv_cache"] == out["front_only"] == out["direct"]
    assert prompt["front_only"] < 0.7 * prompt["direct"]  # six views -> one
    # the system layout moves the same text into a system turn (Qwen then drops its default system prompt)
    assert abs(prompt["kv_cache"] - prompt["front_only"]) <= 12


def test_latency_modes(bench_ds, qwen_test):
    from llavida_core.inference.bench import latency

    modes = ("direct", "front_only", "kv_cache", "compact")  # full's ~1k-token roll-out is left to the bench
    out = latency(qwen_test, bench_ds, samples=1, repeats=1, image_size=(160, 90), modes=modes)
    res = out["modes"]
    assert list(res) == list(modes)
    for m in res.values():
        assert {"prefill_ms", "rollout_ms", "total_ms", "prompt_tokens", "output_tokens"} <= set(m)
        assert m["prefill_ms"] > 0 and m["rollout_ms"] > 0
    assert res["front_only"]["cached_prefix_tokens"] == 0
    assert res["kv_cache"]["cached_prefix_tokens"] > 200  # the constant instruction, computed once
    assert res["kv_cache"]["output_tokens"] == res["front_only"]["output_tokens"]
    assert set(out["ratios"]) >= {"kv_cache_prefill_over_front_only", "front_only_prefill_over_direct"}


def test_sampling_bench(bench_ds, qwen_test):
    from llavida_core.inference.bench import sampling

    out = sampling(qwen_test, bench_ds, k=2, new_tokens=2, repeats=1, image_size=(160, 90))
    assert out["naive_ms"] > 0 and out["shared_prefix_ms"] > 0 and out["k"] == 2
    assert out["prompt_tokens"] > 500  # the six-view full prompt


def test_answer_tokens_cli(tmp_path, capsys):
    """Real vocabularies: the direct answer near the paper's ~96 / ~111 tokens, the compact one near our
    targets (<= 45 / <= 55 at the median)."""
    pytest.importorskip("quicktok", reason="benchmark extra (quicktok-v1) not installed")
    from llavida_core.cli import main

    out = tmp_path / "tok.json"
    with pytest.raises(SystemExit) as exc:
        main(["bench", "answer-tokens", "--scenes", "1", "--json", "--output", str(out)])
    assert exc.value.code in (0, None)
    res = json.loads(out.read_text())
    assert json.loads(capsys.readouterr().out) == res
    l3, qw = res["encodings"]["llama3"], res["encodings"]["qwen3"]
    assert 85 <= l3["direct"]["median"] <= 110 and 100 <= qw["direct"]["median"] <= 125
    assert l3["compact"]["median"] <= 45 and qw["compact"]["median"] <= 55
    assert l3["full"]["median"] > 3 * l3["direct"]["median"]
