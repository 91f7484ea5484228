"""Planning evaluation (docs/metrics.md): both protocols, meta-action accuracy, baselines, reports.

Public API (see docs/metrics.md)::

    gt = load_gt(dataset_dir, "llavida", "val")          # or load_gt(folder, "agentdriver")
    preds = load_predictions("pred.json")                # token -> array | ParsedAnswer
    out = evaluate(preds, gt, protocols=("stp3", "uniad"), allow_missing=False)   # the OUT.json dict
    blocks = evaluate_arrays(pred, gt_traj, gt_mask, occ_stp3_packed, occ_uniad_packed)
    export_agentdriver(gt, out_dir)                      # the community's four pickles
"""

from llavida_core.evaluation.evaluator import Evaluation, evaluate, run_evaluation
from llavida_core.evaluation.groundtruth import GroundTruth, export_agentdriver, load_gt, save_gt_npz
from llavida_core.evaluation.loaders import coerce_prediction, load_predictions
from llavida_core.evaluation.meta_actions import meta_action_accuracy
from llavida_core.evaluation.metrics import PROTOCOLS, evaluate_arrays
from llavida_core.evaluation.report import write_report
from llavida_core.evaluation.safe_pickle import safe_load

__all__ = [
           "PROTOCOLS",
           "Evaluation",
           "GroundTruth",
           "coerce_prediction",
           "evaluate",
           "evaluate_arrays",
           "export_agentdriver",
           "load_gt",
           "load_predictions",
           "meta_action_accuracy",
           "run_evaluation",
           "safe_load",
           "save_gt_npz",
           "write_report",
]
