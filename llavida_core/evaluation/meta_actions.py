"""Meta-action accuracy (paper appendix, Table "meta-accuracy"): lateral and longitudinal separately,
per interval at 1/2/3 s, and cumulative (correct at k only if every interval up to k is correct)."""

from __future__ import annotations

import numpy as np

from llavida_core.evaluation.metrics import HORIZONS


def meta_action_accuracy(pred_actions, gt_actions) -> dict:
    """``pred_actions`` / ``gt_actions``: (M, 3, 2) strings, [interval][lateral, longitudinal].

    A prediction row of ``None`` (an answer whose action list did not parse) counts as wrong everywhere.
    Accuracies are in percent.
    """
    gt = np.asarray(gt_actions, dtype=str)
    m = gt.shape[0]
    if m == 0:
        raise ValueError("no samples for meta-action accuracy")
    correct = np.zeros((m, 3, 2), dtype=bool)
    for i, row in enumerate(pred_actions):
        if row is not None:
            correct[i] = np.asarray(row, dtype=str).reshape(3, 2) == gt[i]
    cumulative = np.logical_and.accumulate(correct, axis=1)
    out = {}
    for j, axis in enumerate(("lateral", "longitudinal")):
        out[axis] = {
            "per_interval": {h: 100.0 * int(correct[:, k, j].sum()) / m for k, h in enumerate(HORIZONS)},
            "cumulative": {h: 100.0 * int(cumulative[:, k, j].sum()) / m for k, h in enumerate(HORIZONS)},
        }
    out["num_samples"] = m
    return out
