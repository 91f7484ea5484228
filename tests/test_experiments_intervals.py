"""Intervals and verdicts in compare / ablate tables, one seed and several (``--seeds``)."""

import json

import numpy as np
import pytest

from llavida_core.cli import main
from llavida_core.errors import UserError
from llavida_core.evaluation import per_sample
from llavida_core.experiments_intervals import intervals, markdown, reference_rows


def _write(run_dir, stage, tokens, l2):
    """A per-sample file whose every step's L2 is the sample's value (so its avg L2 is that value)."""
    n = len(tokens)
    steps = np.repeat(np.asarray(l2, dtype=np.float64)[:, None], 6, axis=1)
    arrays = {"tokens": np.array(tokens, dtype=np.str_), "parsed": np.ones(n, dtype=bool)}
    for p in ("uniad", "stp3"):
        arrays[f"{p}_l2"] = steps
        arrays[f"{p}_collision"] = np.zeros((n, 6), dtype=bool)
    path = run_dir / "eval" / f"{stage}_per_sample.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    per_sample.write(path, arrays)
    return path


def _rows(names, stage="tpo"):
    return {n: {"stage": stage, "run": f"runs/{n}"} for n in names}


def test_references_follow_the_issue():
    assert reference_rows(["a", "b", "c"], "compare") == {"a": None, "b": "a", "c": "a"}
    assert reference_rows(["no_ego", "full"], "ablate") == {"no_ego": "full", "full": None}
    names = ["q / SFT", "q / SFT+TPO", "i / SFT", "i / SFT+GRPO"]
    assert reference_rows(names, "compare", objectives=True) == {
        "q / SFT": None, "q / SFT+TPO": "q / SFT", "i / SFT": "q / SFT", "i / SFT+GRPO": "i / SFT"}


def test_one_seed_a_constant_shift_is_better_and_the_table_says_seed_noise_is_not_counted(tmp_path):
    rng = np.random.default_rng(0)
    base = rng.uniform(1.0, 2.0, 200)
    tokens = [f"t{i}" for i in range(200)]
    _write(tmp_path / "runs" / "a", "tpo", tokens, base)
    _write(tmp_path / "runs" / "b", "tpo", tokens, base - 0.1)
    _write(tmp_path / "runs" / "c", "tpo", tokens, base)  # identical to the reference
    result = intervals([tmp_path], [_rows(["a", "b", "c"])], "compare")
    assert result["samples"] == 200 and result["seeds"] == 1
    b = result["rows"]["b"]
    assert b["reference"] == "a" and b["comparison"]["verdict"] == "better"
    assert b["comparison"]["diff_low"] == pytest.approx(-0.1) and b["comparison"]["diff_high"] == pytest.approx(-0.1)
    assert result["rows"]["c"]["comparison"]["verdict"] == "not distinguishable"
    a = result["rows"]["a"]["uniad"]
    assert a["mean"] == pytest.approx(base.mean()) and a["low"] < a["mean"] < a["high"]
    assert "comparison" not in result["rows"]["a"]
    text = "\n".join(markdown(result, "Backbone"))
    assert "seed noise is not counted" in text
    cells = [c.strip() for c in next(x for x in text.splitlines() if x.startswith("| b |")).strip("|").split("|")]
    c = b["comparison"]
    assert cells[3:] == ["a", f"{c['rel']:+.1f} % [{c['rel_low']:+.1f} %, {c['rel_high']:+.1f} %]", "better"]
    assert c["rel_high"] < 0


def test_seeds_count_seed_noise_and_pair_on_shared_tokens(tmp_path):
    rng = np.random.default_rng(1)
    tokens = [f"t{i}" for i in range(100)]
    dirs, rows = [], []
    for s, shift in enumerate((-0.3, 0.0, 0.3)):  # the seeds disagree: only seed noise decides
        d = tmp_path / f"seed-{s}"
        base = rng.uniform(1.0, 2.0, 100)
        _write(d / "runs" / "full", "sft", tokens, base)
        _write(d / "runs" / "no_ego", "sft", tokens[::-1], (base + shift)[::-1])  # other order, same tokens
        dirs.append(d)
        rows.append(_rows(["no_ego", "full"], "sft"))
    result = intervals(dirs, rows, "ablate")
    c = result["rows"]["no_ego"]["comparison"]
    assert result["seeds"] == 3 and c["seeds"] == 3 and c["verdict"] == "not distinguishable"
    assert c["diff"] == pytest.approx(0.0, abs=1e-9)
    assert "hierarchical bootstrap over 3 seeds" in "\n".join(markdown(result))


def test_rows_without_scores_are_left_out_and_disjoint_rows_refused(tmp_path):
    _write(tmp_path / "runs" / "a", "tpo", ["x", "y"], [1.0, 2.0])
    result = intervals([tmp_path], [_rows(["a", "b"])], "compare")
    assert list(result["rows"]) == ["a"] and "b" in result["left_out"]
    _write(tmp_path / "runs" / "b", "tpo", ["z"], [1.0])
    with pytest.raises(UserError, match="no val sample in common"):
        intervals([tmp_path], [_rows(["a", "b"])], "compare")


@pytest.mark.parametrize("argv, needle", [
    (["--seeds", "0,0"], "seed 0 is given twice"),
    (["--seeds", ""], "at least one seed"),
    (["--seeds", "a"], "not an integer"),
    (["--seeds", "0,1", "--seed", "3"], "not both"),
])
def test_bad_seeds_are_one_line_exit_2(argv, needle, capsys, tmp_path):
    for command in (["compare", "--backbones", "qwen25vl"], ["ablate", "--backbone", "qwen25vl"]):
        with pytest.raises(SystemExit) as exc:
            main([*command, "--preset", "test", *argv, "--output", str(tmp_path / "exp")])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and needle in err and err.strip().count("\n") == 0, err
        assert not (tmp_path / "exp").exists()


def test_compare_over_two_seeds_writes_each_seed_and_the_interval_table(tmp_path, capsys):
    out = tmp_path / "exp"
    with pytest.raises(SystemExit) as exc:
        main(["compare", "--backbones", "qwen25vl,internvl", "--preset", "test", "--stages", "build,sft,eval",
              "--seeds", "0,1", "--latency-samples", "0", "--output", str(out)])
    assert exc.value.code in (0, None)
    result = json.loads((out / "comparison_seeds.json").read_text())
    assert result["seeds"] == [0, 1] and result["runs"] == ["seed-0", "seed-1"]
    for k in (0, 1):
        one = json.loads((out / f"seed-{k}" / "comparison.json").read_text())
        assert set(one["backbones"]) == {"qwen25vl", "internvl"}
        assert one["intervals"]["seeds"] == 1  # each seed's own table: sample noise only
    # the synthetic data is made once: the second seed's files are the first seed's (hard links)
    first = next((out / "seed-0" / "data" / "synthetic").rglob("*.json"))
    twin = out / "seed-1" / "data" / "synthetic" / first.relative_to(out / "seed-0" / "data" / "synthetic")
    assert twin.stat().st_ino == first.stat().st_ino
    rows = result["intervals"]["rows"]
    assert rows["internvl"]["reference"] == "qwen25vl" and rows["internvl"]["comparison"]["seeds"] == 2
    for k, name in enumerate(("qwen25vl", "internvl")):  # the mean is the seeds' mean of each seed's mean
        means = [json.loads((out / f"seed-{s}" / "comparison.json").read_text())["intervals"]["rows"][name]
                 ["uniad"]["mean"] for s in (0, 1)]
        assert rows[name]["uniad"]["mean"] == pytest.approx(np.mean(means))
    md = (out / "comparison_seeds.md").read_text()
    assert "hierarchical bootstrap over 2 seeds" in md and "| internvl |" in md
