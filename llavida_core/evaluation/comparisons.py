"""The ``comparisons`` block of a report: each pair of systems on their shared tokens, every metric with
its 95 % paired bootstrap interval and a verdict (:mod:`.stats`, docs/metrics.md "Comparisons")."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from llavida_core.evaluation import per_sample, stats

# metric key -> (label, protocol, per-sample function); lower is better for each
METRICS = {
    "uniad_l2": ("UniAD avg L2", "uniad", per_sample.sample_avg_l2),
    "stp3_l2": ("ST-P3 avg L2", "stp3", per_sample.sample_avg_l2),
    "uniad_collision": ("UniAD avg collision", "uniad", per_sample.sample_avg_collision),
}
HEADLINE = "uniad_l2"


def sample_ccr(arrays: dict) -> np.ndarray:
    """(N,) each sample's CCR (%) averaged over 1/2/3 s; their mean over scored samples is ``ccr.avg``."""
    from llavida_core.evaluation.curb import HORIZON_STEPS

    curb = arrays["curb"]
    return 100.0 * np.mean([curb[:, :k].any(axis=1) for k in HORIZON_STEPS], axis=0)


def compare(a: dict, b: dict, name_a: str, name_b: str) -> dict:
    """b against a: ``{"a", "b", "samples", "<metric>": Comparison dict + "sentence"}`` on shared tokens."""
    rows_a, rows_b = per_sample.shared(a, b, name_a, name_b)
    out: dict = {"a": name_a, "b": name_b, "samples": int(len(rows_a))}
    for key, (label, protocol, fn) in METRICS.items():
        if not all(f"{protocol}_l2" in s for s in (a, b)):
            continue
        c = stats.paired(fn(a, protocol)[rows_a], fn(b, protocol)[rows_b])
        out[key] = {**c.as_dict(), "sentence": stats.sentence(name_b, name_a, label, c)}
    if "map_scored" in a and "map_scored" in b:
        both = a["map_scored"][rows_a] & b["map_scored"][rows_b]
        if both.any():
            c = stats.paired(sample_ccr(a)[rows_a][both], sample_ccr(b)[rows_b][both])
            out["ccr"] = {**c.as_dict(), "sentence": stats.sentence(name_b, name_a, "CCR", c)}
    return out


def block(systems: dict[str, dict], pairs: list[tuple[str, str]], titles: dict[str, str]) -> dict:
    """``{"<b>_vs_<a>": compare(...)}`` for each (b, a) in ``pairs`` whose two systems exist."""
    out = {}
    for b, a in pairs:
        if a in systems and b in systems:
            out[f"{b}_vs_{a}"] = compare(systems[a], systems[b], titles.get(a, a), titles.get(b, b))
    return out


def per_sample_path(out_json) -> Path:
    """Where ``llavida evaluate --output OUT.json`` keeps its per-sample scores: ``OUT.per_sample.npz``."""
    out_json = Path(out_json)
    return out_json.with_name(out_json.stem + ".per_sample.npz")


def against_files(ours: dict, name: str, others: dict[str, str]) -> tuple[dict, list[str]]:
    """``evaluate --compare NAME=OUT.json``: ours against each other OUT whose per-sample file lies beside it,
    paired on the shared tokens. Returns (the comparisons block, notes for the ones that cannot be paired)."""
    out, notes = {}, []
    for other, path in others.items():
        sibling = per_sample_path(path)
        if not sibling.is_file():
            notes.append(f"--compare {other}: no {sibling.name} beside {path}, so no paired interval "
                         "(write it with `llavida evaluate --output`)")
            continue
        theirs = per_sample.read(sibling)
        out[f"{name}_vs_{other}"] = compare(theirs, ours, other, name)
    return out, notes
