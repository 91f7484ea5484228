"""The train report's verdict: standing-still scoring of unparsed answers and the one-line comparison."""

import numpy as np

from llavida_core.answer import parse_answer
from llavida_core.evaluation.groundtruth import GroundTruth
from llavida_core.evaluation.metrics import GRID
from llavida_core.training.verdict import plot_l2, standstill_out, verdict_lines


def _gt(n=3):
    traj = np.array([[[0.0, 4.0 * (k + 1)] for k in range(6)]] * n)
    occ = np.zeros((n, 6, GRID, GRID), dtype=bool)
    return GroundTruth(tokens=[f"t{i}" for i in range(n)], traj=traj, traj_mask=np.ones_like(traj),
                       occ={"stp3": occ, "uniad": occ})


def _answer(scale):
    steps = ";".join(f"+000,+{round(400 * scale):03d}" for _ in range(6))
    return parse_answer(f"### traj-cm:{steps};SM,SM,SM")


def test_unparsed_answers_count_as_standing_still():
    gt = _gt()
    exact = {"t0": _answer(1.0), "t1": _answer(1.0), "t2": parse_answer("no answer")}
    out = standstill_out(exact, gt)
    assert out["parse_rate"] == 2 / 3 and out["uniad"]["num_samples"] == 3
    # the standing-still sample is off by the GT's own distance at 1/2/3 s (8, 16, 24 m): mean 16 m over 3
    assert abs(out["uniad"]["l2"]["avg"] - 16 / 3) < 1e-6


def test_verdict_line_says_whether_each_stage_beats_constant_velocity(tmp_path):
    def out(uniad, stp3, rate=1.0):
        block = lambda v: {"l2": {"1s": v, "2s": v, "3s": v, "avg": v}}  # noqa: E731
        return {"uniad": block(uniad), "stp3": block(stp3), "parse_rate": rate}

    scored = {"sft": out(1.2, 0.7, 0.99), "tpo": out(1.9, 0.6)}
    baselines = {"constant-velocity": out(1.5, 0.8), "ego-mlp": out(0.6, 0.3)}
    lines = verdict_lines(scored, baselines, {"sft": "SFT", "tpo": "SFT+TPO"})
    assert lines[0].startswith("- **SFT**: avg L2 1.20 m UniAD / 0.70 m ST-P3, 99 % of answers parse — beats constant")
    assert "ego-MLP 0.60 / 0.30 m" in lines[0]
    assert "beats (ST-P3 only) constant velocity (1.50 / 0.80 m)" in lines[1]
    plot_l2(scored, baselines, {"sft": "SFT"}, tmp_path / "l2.png")
    assert (tmp_path / "l2.png").read_bytes()[:4] == b"\x89PNG"
