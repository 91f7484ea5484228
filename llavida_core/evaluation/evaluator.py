"""The evaluator end to end: predictions + GT -> the OUT.json dict (coverage rules of docs/metrics.md "Inputs")."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from llavida_core.errors import UserError
from llavida_core.evaluation.groundtruth import GroundTruth
from llavida_core.evaluation.loaders import coerce_prediction
from llavida_core.evaluation.meta_actions import meta_action_accuracy
from llavida_core.evaluation.metrics import PROTOCOLS, aggregate, per_sample

SCHEMA_VERSION = 1


@dataclass
class Evaluation:
    """OUT.json plus the per-sample arrays the report draws from."""

    out: dict
    gt_index: np.ndarray  # (M,) rows of the GT that were scored
    pred: np.ndarray  # (M, 6, 2)
    per_sample: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # protocol -> per_sample()
    unparsed_reasons: dict[str, str] = field(default_factory=dict)
    missing_tokens: list[str] = field(default_factory=list)


def _check_protocols(protocols) -> tuple[str, ...]:
    protocols = tuple(dict.fromkeys(protocols))  # keep order, drop repeats
    for p in protocols:
        if p not in PROTOCOLS:
            raise UserError(f"unknown protocol {p!r}; known: {', '.join(PROTOCOLS)}")
    if not protocols:
        raise UserError("no protocol to evaluate")
    return protocols


def run_evaluation(predictions: Mapping[str, object], gt: GroundTruth, protocols=PROTOCOLS,
                   allow_missing: bool = False) -> Evaluation:
    """Score ``predictions`` (token -> (6, 2) array-like or :class:`ParsedAnswer`) against ``gt``.

    Without ``allow_missing`` a GT token lacking a usable prediction is a UserError naming it; with it the
    scores cover the usable tokens and ``coverage.complete`` is false.
    """
    protocols = _check_protocols(protocols)
    gt_tokens = set(gt.tokens)
    # entries a loader dropped unread (load_predictions(path, gt.tokens)) plus those given here
    extra = getattr(predictions, "extra_tokens", 0) + sum(1 for t in predictions if t not in gt_tokens)
    rows, trajs, actions, has_text = [], [], [], []
    missing: list[str] = []
    unparsed: dict[str, str] = {}
    for i, token in enumerate(gt.tokens):
        if token not in predictions:
            missing.append(token)
            continue
        value = predictions[token]
        traj, acts, reason = coerce_prediction(token, value)
        if traj is None:
            unparsed[token] = reason or "unparsed"
            continue
        rows.append(i)
        trajs.append(traj)
        actions.append(acts)
        has_text.append(not isinstance(value, (np.ndarray, list, tuple)))
    if (missing or unparsed) and not allow_missing:
        if missing:
            first = f"no prediction for GT token {missing[0]}"
        else:
            token = next(iter(unparsed))
            first = f"the answer for GT token {token} does not parse ({unparsed[token]})"
        raise UserError(f"{first} ({len(missing)} missing, {len(unparsed)} unparsed of {len(gt)} GT tokens); "
                        f"--allow-missing scores the covered tokens")
    if not rows:
        raise UserError(f"no GT token has a usable prediction ({len(missing)} missing, {len(unparsed)} unparsed)")

    idx = np.asarray(rows, dtype=np.int64)
    pred = np.stack(trajs)
    out: dict = {"schema_version": SCHEMA_VERSION}
    evaluation = Evaluation(out, idx, pred, unparsed_reasons=unparsed, missing_tokens=missing)
    full = len(idx) == len(gt)
    for protocol in protocols:
        if protocol not in gt.occ:
            raise UserError(f"the GT has no occupancy maps for protocol {protocol}")
        packed = gt.occ[protocol] if full else gt.occ[protocol][idx]
        values = per_sample(pred, gt.traj[idx], gt.traj_mask[idx], packed, protocol)
        evaluation.per_sample[protocol] = values
        block = aggregate(values, protocol)
        block["occupancy"] = gt.occ_source.get(protocol, "unknown")
        out[protocol] = block

    text_rows = [k for k, t in enumerate(has_text) if t]
    if gt.meta_actions is not None and text_rows:
        out["meta_action"] = meta_action_accuracy([actions[k] for k in text_rows],
                                                  gt.meta_actions[idx[text_rows]])
    out["coverage"] = {"complete": not missing and not unparsed, "missing": len(missing),
                       "unparsed": len(unparsed), "extra_tokens": extra, "unparsed_tokens": list(unparsed)}
    return evaluation


def evaluate(predictions: Mapping[str, object], gt: GroundTruth, protocols=PROTOCOLS,
             allow_missing: bool = False) -> dict:
    """The OUT.json dict (see ``docs/metrics.md`` and ``docs/evaluate-output.schema.json``)."""
    return run_evaluation(predictions, gt, protocols, allow_missing).out
