"""Intervals and verdicts for the rows of ``llavida compare`` / ``llavida ablate`` (one seed or several).

Each row's scored model left ``RUN/eval/<stage>_per_sample.npz``; over the seeds' experiment directories a
row's scores stack to (seeds, samples) and :func:`llavida_core.evaluation.stats.hierarchical` gives the mean's
95 % interval and, against the row's reference, the paired verdict with seed noise counted (one seed: the
paired bootstrap, and the table says seed noise is not counted). The reference row: ``full`` for ablations,
the first backbone for backbones, and with ``--objectives`` the backbone's own SFT row for its RL models
(the first backbone's SFT row for the other SFT rows).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from llavida_core.errors import UserError
from llavida_core.evaluation import per_sample, stats

PROTOCOLS = ("uniad", "stp3")
SFT_TITLE = "SFT"


def reference_rows(names: list[str], kind: str, objectives: bool = False) -> dict[str, str | None]:
    """row -> the row it is compared with (None for the reference itself)."""
    if kind == "ablate":
        ref = "full" if "full" in names else names[0]
        return {n: (None if n == ref else ref) for n in names}
    if not objectives:
        return {n: (None if n == names[0] else names[0]) for n in names}
    first_sft = next((n for n in names if n.endswith(f" / {SFT_TITLE}")), names[0])
    refs = {}
    for n in names:
        own_sft = n.rsplit(" / ", 1)[0] + f" / {SFT_TITLE}"
        ref = own_sft if own_sft in names and n != own_sft else (first_sft if n != first_sft else None)
        refs[n] = ref
    return refs


def _score_file(seed_dir: Path, row: dict) -> Path | None:
    if not row.get("stage") or not row.get("run"):
        return None
    path = Path(seed_dir) / row["run"] / "eval" / f"{row['stage']}_per_sample.npz"
    return path if path.is_file() else None


def load_rows(seed_dirs: list[Path], rows_per_seed: list[dict[str, dict]]) -> tuple[dict, dict[str, str]]:
    """row -> its per-sample arrays in each seed (rows every seed scored), and row -> why it was left out."""
    found, left = {}, {}
    for name in rows_per_seed[0]:
        paths = [_score_file(d, rows.get(name, {})) for d, rows in zip(seed_dirs, rows_per_seed)]
        if any(p is None for p in paths):
            left[name] = "no per-sample scores in every seed (run its eval stage)"
            continue
        found[name] = [per_sample.read(p) for p in paths]
    return found, left


def _common_tokens(found: dict) -> list[str]:
    sets = [set(a["tokens"].tolist()) for runs in found.values() for a in runs]
    common = set.intersection(*sets) if sets else set()
    first = next(iter(found.values()))[0]["tokens"].tolist()
    return [t for t in first if t in common]


def _stack(runs: list[dict], tokens: list[str], protocol: str) -> np.ndarray:
    out = []
    for arrays in runs:
        index = {t: i for i, t in enumerate(arrays["tokens"].tolist())}
        out.append(per_sample.sample_avg_l2(arrays, protocol)[[index[t] for t in tokens]])
    return np.stack(out)


def intervals(seed_dirs: list[Path], rows_per_seed: list[dict[str, dict]], kind: str,
              objectives: bool = False) -> dict:
    """``{"seeds", "samples", "rows": {row: {uniad, stp3: {mean, low, high}, reference, comparison}},
    "left_out": {row: reason}}``; rows are paired on the val tokens every row and seed scored."""
    found, left = load_rows(seed_dirs, rows_per_seed)
    if not found:
        return {"seeds": len(seed_dirs), "samples": 0, "rows": {}, "left_out": left}
    tokens = _common_tokens(found)
    if not tokens:
        raise UserError(f"{seed_dirs[0]}: the rows scored no val sample in common (different splits or datasets)")
    scores = {n: {p: _stack(runs, tokens, p) for p in PROTOCOLS} for n, runs in found.items()}
    refs = reference_rows(list(found), kind, objectives)
    rows = {}
    for name, by_protocol in scores.items():
        row: dict = {}
        for p, s in by_protocol.items():
            c = stats.hierarchical(np.zeros_like(s), s)  # the interval of the mean itself
            row[p] = {"mean": c.mean_b, "low": c.diff_low, "high": c.diff_high}
        ref = refs[name]
        row["reference"] = ref
        if ref is not None:
            c = stats.hierarchical(scores[ref]["uniad"], by_protocol["uniad"])
            row["comparison"] = {**c.as_dict(), "sentence": stats.sentence(name, ref, "UniAD avg L2", c)}
        rows[name] = row
    return {"seeds": len(seed_dirs), "samples": len(tokens), "rows": rows, "left_out": left}


def _change(c: dict) -> str:
    if c.get("rel") is None or c.get("rel_low") is None:
        return f"{c['diff']:+.3f} m [{c['diff_low']:+.3f}, {c['diff_high']:+.3f}]"
    return f"{c['rel']:+.1f} % [{c['rel_low']:+.1f} %, {c['rel_high']:+.1f} %]"


def markdown(result: dict, what: str = "row") -> list[str]:
    """The interval table (mean [95 %] per protocol, change and verdict against the reference row)."""
    k, n = result["seeds"], result["samples"]
    if not result["rows"]:
        return ["## Intervals", "", "No row has per-sample scores (run the eval stage).", ""]
    how = (f"hierarchical bootstrap over {k} seeds, then samples" if k > 1
           else "paired bootstrap over samples; one seed, so seed noise is not counted")
    lines = ["## Intervals", "",
             f"Mean avg L2 over {n} val samples with its 95 % interval ({how}); unparsed answers scored as "
             "standing still. The change and verdict are on UniAD avg L2 against the reference row.", "",
             f"| {what} | UniAD avg L2 (m) | ST-P3 avg L2 (m) | against | UniAD change | verdict |",
             "|---|---|---|---|---|---|"]
    for name, row in result["rows"].items():
        cells = [f"{row[p]['mean']:.3f} [{row[p]['low']:.3f}, {row[p]['high']:.3f}]" for p in PROTOCOLS]
        c = row.get("comparison")
        tail = [row["reference"], _change(c), c["verdict"]] if c else ["(reference)", "—", "—"]
        lines.append("| " + " | ".join([name, *cells, *tail]) + " |")
    lines += [""] + [f"- {name}: left out, {why}" for name, why in result.get("left_out", {}).items()]
    return lines + [""]


def over_seeds(out: Path, seeds: list[int], run, *, kind: str, objectives: bool = False) -> dict:
    """``--seeds``: ``run(seed_out, seed)`` (the whole experiment, resumable) in ``OUT/seed-<k>`` for each seed,
    the first seed's synthetic data hard-linked into the others (it does not depend on the run seed), then
    ``OUT/<stem>_seeds.{json,md}``: each row's mean with its hierarchical interval and verdict."""
    from llavida_core.io import write_json, write_text
    from llavida_core.training.seeds import seed_dir, share_synthetic

    stem, key = ("comparison", "backbones") if kind == "compare" else ("ablation", "ablations")
    dirs = [seed_dir(out, s) for s in seeds]
    results = []
    for k, (seed, d) in enumerate(zip(seeds, dirs)):
        if k:
            (d / "data").mkdir(parents=True, exist_ok=True)
            share_synthetic(dirs[0] / "data", d / "data")
        results.append(run(d, seed))
    result = {"seeds": seeds, "runs": [d.name for d in dirs],
              "intervals": intervals(dirs, [r[key] for r in results], kind, objectives)}
    what = "Backbone" if kind == "compare" else "Ablation"
    text = [f"# {what}s over seeds {', '.join(map(str, seeds))}", "",
            f"Each seed's own table: {', '.join(f'`{d.name}/{stem}.md`' for d in dirs)}.", "",
            *markdown(result["intervals"], what)]
    write_json(Path(out) / f"{stem}_seeds.json", result)
    write_text(Path(out) / f"{stem}_seeds.md", "\n".join(text))
    return result
