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
    from llavida_core.inference.sampling import greedy_answers
    from llavida_core.training.sampling import encode_prompts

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


def run_eval(ctx) -> None:
    from llavida_core.evaluation.baselines import run_baseline
    from llavida_core.evaluation.evaluator import run_evaluation
    from llavida_core.evaluation.groundtruth import load_gt
    from llavida_core.evaluation.report import write_report

    rt, cfg, work = ctx.state["runtime"], ctx.config, ctx.work
    split = cfg.eval.split
    dataset = rt.eval_dataset()
    samples = rt.samples(split, limit=cfg.eval.max_samples, evaluation=True, subset=cfg.eval.subset)
    if not samples:
        from llavida_core.errors import UserError

        raise UserError(f"{dataset.root}: no {split} records to evaluate")
    gt = subset_gt(load_gt(dataset.root, split=split), [s.token for s in samples])
    stages, evaluations, standstill = {}, {}, {}
    for stage in MODEL_STAGES:
        if not ctx.complete(stage):
            continue
        answers = predict_stage(rt, stage, samples, work)
        parsed = {t: parse_answer(a) for t, a in answers.items()}
        standstill[stage] = verdict.standstill_out(parsed, gt)
        if any(p.ok for p in parsed.values()):
            ev = run_evaluation(parsed, gt, allow_missing=True)
            stages[stage], evaluations[stage] = ev.out, ev
        else:  # the evaluator scores nothing; keep the count of unparsed answers in the same shape
            stages[stage] = unscored(parsed)
        write_json(work / f"{stage}.json", stages[stage])
    baselines = {}
    for kind in cfg.eval.baselines:
        preds = run_baseline(kind, dataset.root, split=split, seed=cfg.seed)
        baselines[kind] = run_evaluation({t: preds[t] for t in gt.tokens if t in preds}, gt,
                                         allow_missing=True).out
        write_json(work / "baselines" / f"{kind}.json", baselines[kind])
    report = {"stages": stages, "baselines": baselines,
              "standstill": {s: {p: o[p] for p in ("stp3", "uniad", "parse_rate")} for s, o in standstill.items()}}
    pairs_summary = ctx.final("pairs") / "summary.json"
    if pairs_summary.is_file():
        s = read_json(pairs_summary)
        report["pairs"] = {k: s[k] for k in ("count", "dropped", "mean_gap_m", "rejected_unparsed")}
    grpo_summary = ctx.final("grpo") / "train_summary.json"
    if grpo_summary.is_file():
        s = read_json(grpo_summary)
        report["grpo"] = {k: s.get(k) for k in ("steps", "group_size", "rewards", "reward_first", "reward_last")}
    report["perception"] = dataset.perception_source
    if ctx.complete("sft"):
        report["sft_checkpoint"] = sft_checkpoint_note(ctx.run_dir)
    write_json(work / "report.json", report)
    verdict.plot_l2(standstill, baselines, TITLES, work / "l2_horizons.png")
    scored = [s for s in MODEL_STAGES if s in evaluations]
    if scored:
        main = scored[-1]
        compare = {TITLES[s]: stages[s] for s in scored if s != main}
        compare.update(baselines)
        write_report(stages[main], work, evaluation=evaluations[main], gt=gt, dataset=dataset.root, split=split,
                     compare=compare, name=TITLES[main])
        text = (work / "report.md").read_text(encoding="utf-8")
        write_text(work / "report.md", summary_markdown(report, ctx, len(samples)) + "\n" + text)
    else:
        write_text(work / "report.md", summary_markdown(report, ctx, len(samples)))


def unscored(parsed: dict) -> dict:
    """OUT.json of a model none of whose answers parsed: no scores, the coverage says why."""
    return {"schema_version": 1, "stp3": None, "uniad": None,
            "coverage": {"complete": False, "missing": 0, "unparsed": len(parsed), "extra_tokens": 0,
                         "unparsed_tokens": list(parsed)}}


def _fmt(v, nd=3):
    return "—" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else str(v))


def summary_markdown(report: dict, ctx, n: int) -> str:
    cfg = ctx.config
    title = f"# llavida train: {cfg.backbone} ({cfg.preset or cfg.model}), profile `{cfg.profile}`, seed {cfg.seed}"
    lines = [title, "", "## Verdict", "", *verdict.verdict_lines(report.get("standstill", {}), report["baselines"], TITLES),
             "", "Avg L2 over all evaluated samples, an unparsed answer scored as standing still.", "",
             "![L2 per horizon](l2_horizons.png)", "",
             f"{n} {cfg.eval.split} samples; perception `{report['perception']}`. Below: the evaluator's scores "
             "over the answers that parse.", ""]
    rows = [(TITLES[s], o) for s, o in report["stages"].items()] + list(report["baselines"].items())
    lines += ["| method | parsed | UniAD avg L2 (m) | ST-P3 avg L2 (m) | UniAD avg col. (%) |", "|---|---|---|---|---|"]
    for name, o in rows:
        cov = o.get("coverage", {})
        uniad, stp3 = o.get("uniad") or {}, o.get("stp3") or {}
        done = uniad.get("num_samples", 0)
        total = done + cov.get("unparsed", 0) + cov.get("missing", 0)
        lines.append(f"| {name} | {done}/{total} | {_fmt(uniad.get('l2', {}).get('avg'))} | "
                     f"{_fmt(stp3.get('l2', {}).get('avg'))} | {_fmt(uniad.get('collision', {}).get('avg'), 2)} |")
    if "pairs" in report:
        p = report["pairs"]
        lines += ["", (f"TPO pairs: {p['count']} (dropped {p['dropped']}; rejected unparsed "
                       f"{p['rejected_unparsed']}; mean gap {_fmt(p['mean_gap_m'])} m).")]
    if "grpo" in report:
        g = report["grpo"]
        lines += ["", (f"GRPO: {g['steps']} steps, G = {g['group_size']}, reward {' + '.join(g['rewards'])}: mean "
                       f"{_fmt(g['reward_first'])} at the first log, {_fmt(g['reward_last'])} at the last.")]
    if "sft_checkpoint" in report:
        lines += ["", f"TPO reference (best SFT checkpoint): {report['sft_checkpoint']}."]
    return "\n".join(lines) + "\n"
