"""The eval stage: greedy val answers of the SFT, TPO and GRPO models (those whose stage ran), the evaluator
(allow-missing, so unparsed answers are counted, not fatal), the baselines, and ``RUN/eval/report.json`` + the
markdown/PNG report."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from llavida_core.answer import parse_answer
from llavida_core.io import read_json, write_json, write_jsonl, write_text
from llavida_core.training import verdict

MODEL_STAGES = ("sft", "tpo", "grpo")
TITLES = {"sft": "SFT", "tpo": "SFT+TPO", "grpo": "SFT+GRPO"}


def subset_gt(gt, tokens: list[str]):
    """The GT rows of ``tokens`` (in that order)."""
    from dataclasses import replace

    index = gt.index()
    idx = np.asarray([index[t] for t in tokens], dtype=np.int64)
    return replace(gt, tokens=[gt.tokens[i] for i in idx], traj=gt.traj[idx], traj_mask=gt.traj_mask[idx],
                   occ={k: v[idx] for k, v in gt.occ.items()},
                   meta_actions=None if gt.meta_actions is None else gt.meta_actions[idx],
                   meta_actions_cumulative=None if gt.meta_actions_cumulative is None
                   else gt.meta_actions_cumulative[idx])


def predict_stage(rt, stage: str, samples, work: Path) -> dict[str, str]:
    from llavida_core.modelio.generation import greedy_answers
    from llavida_core.modelio.samples import encode_prompts

    cfg = rt.config.eval
    loaded = rt.load_stage_model(stage)
    encoded, prefix = encode_prompts(loaded, samples, direct_prefill=cfg.direct_prefill)
    answers = greedy_answers(loaded, encoded, cfg.max_new_tokens, batch_size=cfg.batch_size, prefix=prefix,
                             desc=f"{stage} answers")
    write_jsonl(work / f"{stage}_answers.jsonl", [{"token": s.token, "text": a} for s, a in zip(samples, answers)])
    return {s.token: a for s, a in zip(samples, answers)}


def sft_checkpoint_note(run_dir: Path) -> str:
    sel = read_json(run_dir / "sft" / "selection.json", "SFT selection")
    return f"{sel['selected']} ({sel['criterion']}: {sel['reason']})"


def _map_values(ev, gt, map_gt):
    """Map metrics of an evaluation's scored rows (None without a map GT)."""
    if map_gt is None or "uniad" not in gt.occ:
        return None
    from llavida_core.evaluation.map_metrics import map_values

    rows = ev.gt_index
    return map_values(ev.pred, gt.traj[rows], gt.traj_mask[rows], gt.occ["uniad"][rows], map_gt, rows)


def _with_map(ev, values) -> dict:
    """The evaluation's OUT with its ``map`` block (``no map`` without map values)."""
    from llavida_core.evaluation.map_metrics import NO_MAP, map_block

    ev.out["map"] = dict(NO_MAP) if values is None else map_block(values)
    return ev.out


def _keep_per_sample(ev, gt, values, parsed_ok, path: Path) -> dict:
    from llavida_core.evaluation import per_sample

    arrays = per_sample.from_evaluation(ev, gt, parsed_ok, values)
    per_sample.write(path, arrays)
    return arrays


def _plot_worst(path: Path, stage: str, ev, gt, values, map_gt) -> None:
    from llavida_core.evaluation.map_plot import plot_worst_ccr

    if values is None or "curb" not in values:
        return
    rows = ev.gt_index[values["index"]]
    plot_worst_ccr(path, TITLES.get(stage, stage), [gt.tokens[i] for i in rows], ev.pred[values["index"]],
                   gt.traj[rows], values["curb"], [map_gt.boundary[i] for i in rows],
                   [map_gt.drivable[i] for i in rows])


def score_stage(rt, stage: str, samples, gt, map_gt, work: Path) -> tuple:
    """(allow-missing OUT, its Evaluation or None, standstill OUT, per-sample arrays) of one model stage."""
    from llavida_core.evaluation.evaluator import run_evaluation

    answers = predict_stage(rt, stage, samples, work)
    parsed = {t: parse_answer(a) for t, a in answers.items()}
    still = verdict.standstill_evaluation(parsed, gt)
    values = _map_values(still, gt, map_gt)
    _with_map(still, values)
    ok = np.array([parsed[gt.tokens[i]].ok for i in still.gt_index], dtype=bool)
    arrays = _keep_per_sample(still, gt, values, ok, work / f"{stage}_per_sample.npz")
    _plot_worst(work / f"worst_ccr_{stage}.png", stage, still, gt, values, map_gt)
    ev = None
    if any(p.ok for p in parsed.values()):
        ev = run_evaluation(parsed, gt, allow_missing=True)
        out = _with_map(ev, _map_values(ev, gt, map_gt))
    else:  # the evaluator scores nothing; keep the count of unparsed answers in the same shape
        out = unscored(parsed)
    write_json(work / f"{stage}.json", out)
    return out, ev, still.out, arrays


def score_baselines(cfg, dataset, gt, map_gt, work: Path) -> tuple[dict, dict]:
    from llavida_core.evaluation.baselines import run_baseline
    from llavida_core.evaluation.evaluator import run_evaluation

    outs, arrays = {}, {}
    for kind in cfg.eval.baselines:
        preds = run_baseline(kind, dataset.root, split=cfg.eval.split, seed=cfg.seed)
        ev = run_evaluation({t: preds[t] for t in gt.tokens if t in preds}, gt, allow_missing=True)
        values = _map_values(ev, gt, map_gt)
        outs[kind] = _with_map(ev, values)
        arrays[kind] = _keep_per_sample(ev, gt, values, None, work / "baselines" / f"{kind}_per_sample.npz")
        write_json(work / "baselines" / f"{kind}.json", outs[kind])
    return outs, arrays


def comparison_pairs(stages) -> list[tuple[str, str]]:
    """(b, a) pairs: each objective against SFT (and GRPO against TPO), each stage against the baselines."""
    pairs = [("tpo", "sft"), ("grpo", "sft"), ("grpo", "tpo")]
    pairs += [(s, base) for s in stages for base in verdict.VERDICT_BASELINES]
    return pairs


def untrained_stages(ctx) -> dict[str, str]:
    """Stages that finished without training (TPO with no pairs copies the SFT model), with why."""
    out = {}
    summary = ctx.final("tpo") / "train_summary.json"
    if ctx.complete("tpo") and summary.is_file() and read_json(summary).get("pairs") == 0:
        out["tpo"] = "not trained: TPO made 0 pairs, so its model is the SFT model copied"
    return out


def run_eval(ctx) -> None:
    from llavida_core.evaluation.comparisons import block
    from llavida_core.evaluation.groundtruth import load_gt

    rt, cfg, work = ctx.runtime, ctx.config, ctx.work
    split = cfg.eval.split
    dataset = rt.eval_dataset()
    samples = rt.samples(split, limit=cfg.eval.max_samples, evaluation=True, subset=cfg.eval.subset)
    if not samples:
        from llavida_core.errors import UserError

        raise UserError(f"{dataset.root}: no {split} records to evaluate")
    full = load_gt(dataset.root, split=split)
    gt = subset_gt(full, [s.token for s in samples])
    map_gt = load_map_gt(dataset, split, gt.tokens)
    stages, evaluations, standstill, arrays = {}, {}, {}, {}
    for stage in MODEL_STAGES:
        if ctx.complete(stage):
            stages[stage], ev, standstill[stage], arrays[stage] = score_stage(rt, stage, samples, gt, map_gt, work)
            if ev is not None:
                evaluations[stage] = ev
    baselines, base_arrays = score_baselines(cfg, dataset, gt, map_gt, work)
    report = {"stages": stages, "baselines": baselines,
              "standstill": {s: {p: o[p] for p in ("stp3", "uniad", "parse_rate", "map")}
                             for s, o in standstill.items()},
              "samples": {"evaluated": len(samples), "of": len(full), "split": split,
                          "subset": cfg.eval.subset if cfg.eval.max_samples else "all"}}
    untrained = untrained_stages(ctx)
    if untrained:
        report["untrained"] = untrained
    trained = {k: v for k, v in arrays.items() if k not in untrained}
    report["comparisons"] = block({**trained, **base_arrays}, comparison_pairs(list(trained)), TITLES)
    _add_summaries(report, ctx, dataset)
    write_json(work / "report.json", report)
    verdict.plot_l2(standstill, baselines, TITLES, work / "l2_horizons.png")
    from llavida_core.training.curves import plot_training_curves

    curves = plot_training_curves(ctx.run_dir, work / "training_curves.png")
    _write_markdown(report, ctx, work, stages, evaluations, gt, dataset, split, len(samples), curves)


def load_map_gt(dataset, split: str, tokens: list[str]):
    """The map GT of the evaluated tokens, or None when the dataset has none (docs/data-format.md "Map GT")."""
    from llavida_core.evaluation.map_gt import load_map_gt as load

    return load(dataset.root, split, tokens)


def _add_summaries(report: dict, ctx, dataset) -> None:
    pairs_summary = ctx.final("pairs") / "summary.json"
    if pairs_summary.is_file():
        s = read_json(pairs_summary)
        report["pairs"] = {k: s[k] for k in ("count", "dropped", "mean_gap_m", "rejected_unparsed")}
        report["pairs"]["drop_reasons"] = dict(s.get("drop_reasons") or {})
    grpo_summary = ctx.final("grpo") / "train_summary.json"
    if grpo_summary.is_file():
        s = read_json(grpo_summary)
        report["grpo"] = {k: s.get(k) for k in ("steps", "group_size", "rewards", "reward_first", "reward_last")}
    report["perception"] = dataset.perception_source
    if ctx.complete("sft"):
        report["sft_checkpoint"] = sft_checkpoint_note(ctx.run_dir)


def _write_markdown(report, ctx, work, stages, evaluations, gt, dataset, split, n, curves: bool = False) -> None:
    """One document: the summary (verdict, samples, tables, map metrics), then the main stage's details."""
    from llavida_core.evaluation.report import write_report

    summary = summary_markdown(report, ctx, n, curves)
    scored = [s for s in MODEL_STAGES if s in evaluations and s not in report.get("untrained", {})]
    if not scored:
        write_text(work / "report.md", summary)
        return
    main = scored[-1]
    write_report(stages[main], work, evaluation=evaluations[main], gt=gt, dataset=dataset.root, split=split,
                 compare=None, name=TITLES[main], level=2, title=f"Details: {TITLES[main]}", tables=False)
    text = (work / "report.md").read_text(encoding="utf-8")
    write_text(work / "report.md", summary + "\n" + text)


def unscored(parsed: dict) -> dict:
    """OUT.json of a model none of whose answers parsed: no scores, the coverage says why."""
    return {"schema_version": 1, "stp3": None, "uniad": None,
            "coverage": {"complete": False, "missing": 0, "unparsed": len(parsed), "extra_tokens": 0,
                         "unparsed_tokens": list(parsed)}}


def _fmt(v, nd=3):
    return "—" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else str(v))


def _map_cells(o: dict) -> str:
    block = o.get("map")
    if block is None:
        return " | ".join(["—"] * 6)
    if block.get("status") != "ok":
        return " | ".join(["no map"] * 6)
    c = block["ccr"]
    return " | ".join([*(_fmt(c[h], 2) for h in ("1s", "2s", "3s", "avg")), _fmt(block["dac"], 1)]) + \
        f" | {_fmt(block['pdms'], 1)}"


def comparison_lines(report: dict) -> list[str]:
    """One line per comparison of the headline metric (and CCR where maps exist), with its interval."""
    lines = []
    for entry in report.get("comparisons", {}).values():
        for key in ("uniad_l2", "ccr"):
            c = entry.get(key)
            if c and (key != "ccr" or c["mean_a"] or c["mean_b"]):  # no curb hit on either side: nothing to say
                lines.append(f"- {c['sentence']}")
    return lines


def _map_summary(o: dict) -> str | None:
    block = (o or {}).get("map") or {}
    if block.get("status") != "ok":
        return None
    return f"CCR {block['ccr']['avg']:.2f} %, DAC {block['dac']:.1f} %, PDMS {block['pdms']:.1f}"


def map_verdict_lines(scored: dict, baselines: dict) -> list[str]:
    """The map metrics of each stage beside the baselines' (all samples, unparsed as standing still)."""
    base = "; ".join(f"{k} {m}" for k, o in baselines.items() if (m := _map_summary(o)))
    lines = []
    for stage, o in scored.items():
        m = _map_summary(o)
        if m:
            lines.append(f"- **{TITLES.get(stage, stage)}** on the map: {m}" + (f" (baselines: {base})." if base else "."))
    if not lines and any((o or {}).get("map", {}).get("status") == "no map" for o in scored.values()):
        lines.append("- Map metrics: no map (the dataroot has no map expansion).")
    return lines


def _rows(report: dict) -> list[tuple[str, dict]]:
    untrained = report.get("untrained", {})
    return [(TITLES[s], o) for s, o in report["stages"].items() if s not in untrained] + \
        list(report["baselines"].items())


def _protocol_table(report: dict, protocol: str) -> list[str]:
    from llavida_core.evaluation.metrics import HORIZONS

    name = verdict.PROTOCOL_NAMES[protocol]
    lines = [f"### {name} protocol", "", "| method | parsed | L2 1s | 2s | 3s | avg (m) | col. 1s | 2s | 3s | avg (%) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for title, o in _rows(report):
        cov, block = o.get("coverage", {}), o.get(protocol) or {}
        done = block.get("num_samples", 0)
        total = done + cov.get("unparsed", 0) + cov.get("missing", 0)
        cells = [_fmt(block.get(m, {}).get(h), 3 if m == "l2" else 2) for m in ("l2", "collision")
                 for h in (*HORIZONS, "avg")]
        lines.append(f"| {title} | {done}/{total} | " + " | ".join(cells) + " |")
    return lines + [""]


def _map_table(report: dict) -> list[str]:
    lines = ["### Map metrics", "", "CCR: curb-collision rate as BEV-Planner; DAC: drivable-area compliance; "
             "PDMS-nuScenes: a variant of NAVSIM's score, not comparable with NAVSIM leaderboards (docs/metrics.md).",
             "", "| method | CCR 1s | 2s | 3s | avg (%) | DAC (%) | PDMS-nuScenes |", "|---|---|---|---|---|---|---|"]
    lines += [f"| {title} | {_map_cells(o)} |" for title, o in _rows(report)]
    return lines + [""]


def _intro(report: dict, ctx) -> list[str]:
    cfg = ctx.config
    title = f"# llavida train: {cfg.backbone} ({cfg.preset or cfg.model}), profile `{cfg.profile}`, seed {cfg.seed}"
    lines = [title, ""]
    if cfg.profile == "test":
        lines += ["**The test profile is a wiring check** (a few steps on two scenes): its numbers say that every "
                  "stage ran, not how well the recipe works. The demo is `--preset tiny`.", ""]
    return lines


def _verdict(report: dict) -> list[str]:
    untrained = report.get("untrained", {})
    scored = {s: o for s, o in report.get("standstill", {}).items() if s not in untrained}
    lines = ["## Verdict", "", *verdict.verdict_lines(scored, report["baselines"], TITLES)]
    lines += [f"- **{TITLES[s]}**: {why}." for s, why in untrained.items()]
    lines += map_verdict_lines(scored, report["baselines"])
    lines += ["", "Avg L2 over all evaluated samples, an unparsed answer scored as standing still. The number a VLM "
              "must beat is the ego-MLP's: it sees only the ego state.", ""]
    compared = comparison_lines(report)
    if compared:
        lines += ["Is each difference real? 95 % paired bootstrap intervals over the same samples (one seed: seed "
                  "noise is not counted; `--seeds` counts it):", "", *compared, ""]
    return lines


def _training_notes(report: dict, curves: bool) -> list[str]:
    lines = []
    if "pairs" in report:
        p = report["pairs"]
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(p.get("drop_reasons", {}).items())) or "none"
        lines += [(f"TPO pairs: {p['count']} (dropped {p['dropped']}: {reasons}; rejected unparsed "
                   f"{p['rejected_unparsed']}; mean gap {_fmt(p['mean_gap_m'])} m)."), ""]
    if "grpo" in report:
        g = report["grpo"]
        lines += [(f"GRPO: {g['steps']} steps, G = {g['group_size']}, reward {' + '.join(g['rewards'])}: mean "
                   f"{_fmt(g['reward_first'])} at the first log, {_fmt(g['reward_last'])} at the last."), ""]
    if "sft_checkpoint" in report:
        lines += [f"TPO reference (best SFT checkpoint): {report['sft_checkpoint']}.", ""]
    if curves:
        lines += ["![Training curves: loss of each stage, TPO's margin, GRPO's reward](training_curves.png)", ""]
    return lines


def summary_markdown(report: dict, ctx, n: int, curves: bool = False) -> str:
    """The summary: verdict first, then the samples, one table per protocol, the map metrics, training."""
    samples = report.get("samples", {})
    counted = (f"{samples['evaluated']} of {samples['of']} {samples['split']} samples (subset: "
               f"{samples['subset']})" if samples else f"{n} samples")
    lines = [*_intro(report, ctx), *_verdict(report), "![L2 per horizon](l2_horizons.png)", "",
             "## Scores", "", f"{counted}; perception `{report['perception']}`. The tables score the answers that "
             "parse (the `parsed` column); the verdict above scores every sample.", ""]
    lines += _protocol_table(report, "uniad") + _protocol_table(report, "stp3") + _map_table(report)
    lines += ["## Training", "", *_training_notes(report, curves)]
    return "\n".join(lines) + "\n"
