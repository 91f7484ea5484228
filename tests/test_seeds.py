"""--seeds: parsing, one run directory per seed with the synthetic data shared, the seed-aware summary."""

from __future__ import annotations

import json

import pytest

from llavida_core.cli import main
from llavida_core.errors import UserError
from llavida_core.training.seeds import parse_seeds


@pytest.mark.parametrize("text, message", [("", "at least one seed"), (" , ", "at least one seed"),
                                           ("0,0", "given twice"), ("-1", "outside"), ("a", "not an integer"),
                                           ("1.5", "not an integer"), ("0,,1", "not an integer")])
def test_bad_seeds_are_one_line(text, message):
    with pytest.raises(UserError, match=message):
        parse_seeds(text)


def test_seeds_parse():
    assert parse_seeds("2, 0,1") == [2, 0, 1] and parse_seeds(None) is None


def test_seed_and_seeds_together_are_refused(capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        main(["train", "--backbone", "qwen25vl", "--preset", "test", "--seed", "1", "--seeds", "0,1",
              "--output", str(tmp_path / "x")])
    assert exc.value.code == 2 and "either --seed or --seeds" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_two_seeds_share_the_data_and_summarise(tmp_path, capsys):
    out = tmp_path / "seeds"
    with pytest.raises(SystemExit) as exc:
        main(["train", "--backbone", "qwen25vl", "--preset", "test", "--seeds", "0,1", "--output", str(out),
              "--stages", "build,sft,eval"])
    assert exc.value.code in (0, None)
    for k in (0, 1):
        assert (out / f"seed-{k}" / "eval" / "sft_per_sample.npz").is_file()
    a = out / "seed-0" / "synthetic" / "v1.0-mini" / "scene.json"
    b = out / "seed-1" / "synthetic" / "v1.0-mini" / "scene.json"
    assert a.read_bytes() == b.read_bytes() and a.stat().st_ino == b.stat().st_ino  # shared, not remade
    report = json.loads((out / "seeds_report.json").read_text())
    assert report["seeds"] == 2 and "sft_vs_constant-velocity" in report["comparisons"]
    row = report["rows"]["sft"]["uniad"]
    assert row["low"] <= row["mean"] <= row["high"]
    text = (out / "seeds_report.md").read_text()
    assert "2 seeds" in text and "hierarchical bootstrap" in text
