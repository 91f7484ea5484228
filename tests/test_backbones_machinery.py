"""The shared backbone machinery (llavida_core/backbones): tokenizer training, pooling, loading, encoding."""

import json

import pytest
import torch

from llavida_core.backbone import BackboneOptions, ModuleKeys
from llavida_core.backbones import tokenizer as bpe
from llavida_core.backbones.encoding import collate, count_images, split_conversation
from llavida_core.backbones.loading import build_on_meta, count_parameters, resolve_source
from llavida_core.backbones.pooling import avg_pool_grid, resolve_tiler, tiler_token_budget
from llavida_core.errors import UserError
from llavida_core.tiler import IDENTITY_TILER, PAPER_TILER, Tiler


# ---------------------------------------------------------------- tokenizer training
def test_bpe_training_is_deterministic_and_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("LLAVIDA_CACHE", str(tmp_path))
    corpus = bpe.driving_corpus(100)
    a = bpe._train(corpus, 600, bpe.QWEN2_SPLIT_REGEX)
    b = bpe._train(corpus, 600, bpe.QWEN2_SPLIT_REGEX)
    assert a == b and len(a[0]) == 600 and len(a[1]) == 600 - 256
    first = bpe.train_bpe(600, corpus_size=100)
    cached = list((tmp_path / "tokenizers").glob("bpe-*.json"))
    assert len(cached) == 1
    # The second call reads the cache: training is not run again.
    monkeypatch.setattr(bpe, "_train", lambda *a: pytest.fail("cache not used"))
    assert bpe.train_bpe(600, corpus_size=100) == first
    assert first[0] == a[0] and first[1] == a[1]
    # Another vocabulary size or split regex is another cache entry (and would train).
    with pytest.raises(pytest.fail.Exception):
        bpe.train_bpe(601, corpus_size=100)


def test_whole_numbers_make_every_three_digit_group_one_token(tmp_path, monkeypatch):
    """LLaMA-3's vocabulary has every 1-3 digit group as a token; a small BPE learns only some of them."""
    monkeypatch.setenv("LLAVIDA_CACHE", str(tmp_path))
    vocab, merges = bpe.train_bpe(600, split_regex=bpe.LLAMA3_SPLIT_REGEX, corpus_size=100)
    ranks = {m: i for i, m in enumerate(merges)}
    numbers = [f"{n:03d}" for n in range(1000)] + [str(n) for n in range(100)]
    assert sum(len(bpe._bpe_pieces(t, ranks)) > 1 for t in numbers) > 100  # what the fix is for
    vocab2, merges2 = bpe.with_whole_numbers(vocab, merges)
    ranks2 = {m: i for i, m in enumerate(merges2)}
    assert all(bpe._bpe_pieces(t, ranks2) == [t] for t in numbers)
    assert merges2[:len(merges)] == merges and all(vocab2[k] == v for k, v in vocab.items())  # only appended
    assert bpe.with_whole_numbers(vocab, merges) == (vocab2, merges2)  # deterministic
    # words tokenize as before: the new merges join digits only
    text = "the ego vehicle keeps lane"
    assert bpe._bpe_pieces(text, ranks2) == bpe._bpe_pieces(text, ranks)


def test_corrupt_cache_entry_is_rebuilt(tmp_path, monkeypatch):
    monkeypatch.setenv("LLAVIDA_CACHE", str(tmp_path))
    want = bpe.train_bpe(500, corpus_size=50)
    (entry,) = (tmp_path / "tokenizers").glob("bpe-*.json")
    entry.write_text("{not json")
    assert bpe.train_bpe(500, corpus_size=50) == want


def test_corpus_covers_the_answer_grammar():
    text = "\n".join(bpe.driving_corpus(50))
    for word in ("TURN_LEFT", "BRAKE_TO_STOP", "### Correct action:", "### 3-second trajectory:", "<think>",
                 "</prediction>", "coordinate instruction", "[(", ")]"):
        assert word in text
    assert any(ch.isdigit() for ch in text)


def test_qwen_and_llama3_splits_differ_on_digits():
    # Qwen splits digits one by one, LLaMA-3 in groups of up to three: merges are trained per regex.
    v_q, _ = bpe._train(["12345 678"] * 20, 300, bpe.QWEN2_SPLIT_REGEX)
    v_l, _ = bpe._train(["12345 678"] * 20, 300, bpe.LLAMA3_SPLIT_REGEX)
    assert "123" not in v_q and "123" in v_l


# ---------------------------------------------------------------- tilers and pooling
def test_tiler_token_budget():
    assert tiler_token_budget(PAPER_TILER, 576) == 720  # LLaVA-NeXT 336 px: 5 views x 576 / 4
    assert tiler_token_budget(PAPER_TILER, 1024) == 1280  # a 448 px view of 14 px patches
    assert tiler_token_budget(IDENTITY_TILER, 576) == 576
    assert tiler_token_budget(Tiler(name="g3", grid=(3, 3), pool=3), 81) == 81


def test_tilers_are_looked_up_by_name_only_in_the_registry():
    from llavida_core.plugins import load_registry

    grid = Tiler(name="g3", grid=(3, 3), pool=3)
    assert resolve_tiler(grid) is grid and resolve_tiler(BackboneOptions().tiler) is PAPER_TILER  # the default
    with pytest.raises(UserError, match=r"'identity' is a name; .*through the plugin registry"):
        resolve_tiler("identity")  # no second table of tilers beside the registry's
    reg = load_registry()
    assert reg.backbone_options(reg.backbone("qwen25vl"), {"tiler": "identity"}).tiler is IDENTITY_TILER
    assert reg.tiler(PAPER_TILER.name) is PAPER_TILER  # the core plugin registers the built-in ones
    with pytest.raises(UserError, match=r"unknown tiler 'nope'; known: anyres_2x2_pool2, identity"):
        reg.tiler("nope")


def test_avg_pool_grid_matches_a_manual_computation():
    g = torch.arange(2 * 5 * 3 * 4, dtype=torch.float32).reshape(2, 5 * 3, 4)  # 2 tiles of a 5x3 grid, dim 4
    pooled = avg_pool_grid(g, 5, 3, 2)
    assert pooled.shape == (2, 3 * 2, 4)
    grid = g.reshape(2, 5, 3, 4)
    manual = torch.stack([torch.stack([grid[:, r:r + 2, c:c + 2].reshape(2, -1, 4).mean(1)
                                       for c in range(0, 3, 2)], 1) for r in range(0, 5, 2)], 1).reshape(2, 6, 4)
    torch.testing.assert_close(pooled, manual)
    assert avg_pool_grid(g, 5, 3, 1) is g


# ---------------------------------------------------------------- module keys
def test_module_keys_longest_prefix_wins():
    keys = ModuleKeys(vision=("model.visual.",), projector=("model.visual.merger.",), language=("lm_head.",))
    assert keys.part_of("model.visual.blocks.0.attn.qkv.weight") == "vision"
    assert keys.part_of("model.visual.merger.mlp.0.weight") == "projector"
    assert keys.part_of("lm_head.weight") == "language"
    assert keys.part_of("something.else") is None


# ---------------------------------------------------------------- sources and meta builds
def test_resolve_source(tmp_path, monkeypatch):
    with pytest.raises(UserError, match="model directory not found"):
        resolve_source(str(tmp_path / "missing"))
    with pytest.raises(UserError, match="no config.json"):
        resolve_source(str(tmp_path))
    (tmp_path / "config.json").write_text("{}")
    assert resolve_source(str(tmp_path)) == (str(tmp_path), {"local_files_only": True})
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    assert resolve_source("org/model") == ("org/model", {"local_files_only": True})
    monkeypatch.setenv("HF_HUB_OFFLINE", "0")
    monkeypatch.delenv("TRANSFORMERS_OFFLINE", raising=False)
    monkeypatch.setenv("HF_ENDPOINT", "http://127.0.0.1:9")  # nothing listens on the discard port
    with pytest.raises(UserError, match=r"hub \(127.0.0.1\) is unreachable"):
        resolve_source("org/not-cached-model")


def test_meta_build_counts_tied_weights_once():
    cfg = {"model_type": "qwen2", "vocab_size": 1000, "hidden_size": 32, "intermediate_size": 64,
           "num_hidden_layers": 1, "num_attention_heads": 2, "num_key_value_heads": 1}
    from transformers import AutoModelForCausalLM

    tied = build_on_meta({**cfg, "tie_word_embeddings": True}, AutoModelForCausalLM.from_config)
    untied = build_on_meta({**cfg, "tie_word_embeddings": False}, AutoModelForCausalLM.from_config)
    assert next(tied.parameters()).device.type == "meta"
    assert count_parameters(untied) - count_parameters(tied) == 1000 * 32


# ---------------------------------------------------------------- encoding helpers
def test_split_conversation_and_count_images():
    msgs = [{"role": "user", "content": [{"type": "image", "view": "CAM_FRONT"}, {"type": "text", "text": "go"}]},
            {"role": "assistant", "content": [{"type": "text", "text": "ans"}]}]
    prompt, ans = split_conversation(msgs, None)
    assert ans == "ans" and len(prompt) == 1 and count_images(prompt) == 1
    with pytest.raises(ValueError, match="not both"):
        split_conversation(msgs, "again")


def test_collate_pads_sequences_and_concatenates_pixels():
    from llavida_core.backbone import Encoded

    def item(n, px):
        return Encoded(inputs={"input_ids": torch.arange(n)[None] + 10, "attention_mask": torch.ones(1, n, dtype=torch.long),
                               "pixel_values": torch.zeros(px, 3)},
                       span_ids=torch.ones(1, n, dtype=torch.long), labels=torch.arange(n)[None])

    batch = collate([item(3, 2), item(5, 4)], pad_token_id=0, padding_side="left")
    assert batch["input_ids"].tolist()[0] == [0, 0, 10, 11, 12]
    assert batch["attention_mask"].tolist()[0] == [0, 0, 1, 1, 1]
    assert batch["labels"].tolist()[0] == [-100, -100, 0, 1, 2]
    assert batch["span_ids"].tolist()[0] == [0, 0, 1, 1, 1]
    assert batch["pixel_values"].shape == (6, 3)
    right = collate([item(3, 2), item(5, 4)], pad_token_id=0)
    assert right["input_ids"].tolist()[0] == [10, 11, 12, 0, 0]
    with pytest.raises(ValueError, match="padding_side"):
        collate([item(3, 2)], pad_token_id=0, padding_side="middle")


def test_vendored_configs_are_the_shared_fixtures():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    fixtures = root.parent / "shared" / "fixtures" / "hf-configs"
    for name in ("qwen25vl", "internvl"):
        vendored = json.loads((root / "plugins" / name / f"{name}.config.json").read_text())
        if fixtures.is_dir():
            assert vendored == json.loads((fixtures / f"{name}.config.json").read_text())
        assert vendored["model_type"] in ("qwen2_5_vl", "internvl")
