"""`llavida perception check`'s report: coverage, score histogram and precision / recall of a detection file
against the nuScenes annotations (the matching itself is :func:`llavida_core.detections.precision_recall`)."""

from __future__ import annotations

import numpy as np

from llavida_core import detections as D
from llavida_core.errors import UserError


def split_sample_tokens(reader, split: str) -> list[str]:
    """Keyframe tokens of a split as the dataset builder splits scenes (scenes by name, samples in time order)."""
    splits = reader.scene_splits()
    scenes = splits["train"] + splits["val"] if split == "all" else splits[split]
    scenes = sorted(scenes, key=lambda s: s["name"])
    return [tok for s in scenes for tok in D.scene_sample_tokens(reader.nusc, s["token"])]


def gt_boxes(nusc, sample_tokens) -> dict[str, list]:
    """token -> [(translation_global, detection class)] of the annotations in the ten detection classes."""
    out = {}
    for token in sample_tokens:
        boxes = []
        for ann_token in nusc.get("sample", token)["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            cls = D.category_to_detection_name(ann["category_name"])
            if cls is not None:
                boxes.append((ann["translation"], cls))
        out[token] = boxes
    return out


def check_report(reader, submission, split: str, *, allow_missing: bool, min_score: float) -> dict:
    """Everything `perception check` prints; a missing sample is an error unless ``allow_missing``."""
    nusc = reader.nusc
    D.check_tokens(submission, (s["token"] for s in nusc.sample))
    tokens = split_sample_tokens(reader, split)
    missing = D.missing_samples(submission, tokens)
    if missing and not allow_missing:
        raise UserError(f"{submission.path}: sample {missing[0]!r} of split {split} is missing from the file "
                        f"({len(missing)} missing in all); pass --allow-missing to count them instead")
    covered = [t for t in tokens if t in submission]
    scores = [d.detection_score for t in covered for d in submission.results[t]]
    pr = D.precision_recall(submission, gt_boxes(nusc, covered), covered, min_score=min_score)
    return {
        "detections_file": str(submission.path),
        "version": reader.version,
        "split": split,
        "samples": len(tokens),
        "covered": len(covered),
        "missing": len(missing),
        "missing_tokens": missing,
        "extra_samples": len(set(submission.results) - set(tokens)),
        "score_histogram": D.score_histogram(np.asarray(scores, dtype=np.float64)),
        "min_score": min_score,
        "precision": pr["precision"],
        "recall": pr["recall"],
        "true_positives": pr["true_positives"],
        "detections": pr["detections"],
        "gt_objects": pr["gt_objects"],
        "match_radius_m": D.MATCH_RADIUS_M,
    }
