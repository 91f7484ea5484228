"""``llavida ablate --labelers rule,model``: the labeler axis of ``ablate`` (paper Table 7 in miniature).

Each row is the unablated recipe on a dataset whose meta-actions one labeler made, built from the same scenes
(the rows share the synthetic dataroot or the ``--dataroot``; the default labeler's row shares the dataset).
Beside the planning metrics, each row scores against the expert labels (``--expert FILE``, else the
``expert_meta_actions.jsonl`` of the dataset's dataroot, when it has one) on the evaluated split's fully
observed intervals: ``labels_vs_expert`` (how often the row's dataset labels agree with the expert) and
``answers_vs_expert`` (the scored model's meta-actions on the samples it answered; an unparsed answer counts
as wrong).
"""

from __future__ import annotations

from pathlib import Path

from llavida_core.data.expert import EXPERT_FILE, HEADS, agreement, read_expert
from llavida_core.errors import UserError
from llavida_core.io import iter_jsonl, read_json


def labeler_overrides(registry, text: str, model_dir: str | None) -> dict[str, dict]:
    """``--labelers a,b`` (+ ``--labeler-model DIR`` for ``model``) as row name -> ``data`` override."""
    from llavida_core.experiments import parse_names

    names = parse_names(text, "--labelers")
    for name in names:
        registry.get("labeler", name)  # unknown: one line listing the known ones
    if "model" in names and model_dir is None:
        raise UserError("--labelers model needs --labeler-model DIR (a folder `llavida labeler train` wrote)")
    if model_dir is not None and "model" not in names:
        raise UserError("--labeler-model goes with --labelers ...,model")
    out = {}
    for name in names:
        options = {"path": str(Path(model_dir).expanduser().resolve())} if name == "model" else {}
        out[name] = {} if name == "rule" else {"options": {"labeler": {"name": name, "options": options}}}
    return out


def labeler_axis(registry, labelers: str | None, model_dir, ablations: str | None,
                 expert) -> dict[str, dict] | None:
    """The rows of ``ablate --labelers`` (None without it); its flags without it, or with ``--ablations``, are
    refused."""
    if labelers is None:
        flag = "--labeler-model" if model_dir is not None else "--expert" if expert is not None else None
        if flag:
            raise UserError(f"{flag} goes with --labelers")
        return None
    if ablations is not None:
        raise UserError("give either --ablations or --labelers, not both (the labeler rows are the full recipe)")
    if expert is not None:
        read_expert(expert)  # a bad file: one line before anything trains
    return labeler_overrides(registry, labelers, None if model_dir is None else str(model_dir))


def _expert_file(dataset: Path, expert: Path | None) -> Path | None:
    if expert is not None:
        return Path(expert)
    meta = read_json(dataset / "metadata.json", "dataset metadata")
    found = Path(meta.get("dataroot", "")) / str(meta.get("version")) / EXPERT_FILE
    return found if found.is_file() else None


def _answer_actions(path: Path) -> dict[str, list | None]:
    from llavida_core.answer import parse_answer

    if not path.is_file():
        return {}
    out = {}
    for row in iter_jsonl(path, "answers file"):
        parsed = parse_answer(row.get("text") or "")
        out[row.get("token")] = [list(p) for p in parsed.meta_actions] if parsed.meta_actions else None
    return out


def expert_scores(run_dir: Path, scored_dir: Path, row: dict, split: str, expert: Path | None) -> dict:
    """The row's labeler (from the metadata of ``run_dir``'s dataset) and its two scores against the expert
    labels; ``scored_dir``: the run whose answers the row shows (another row's, for one not trained)."""
    from llavida_core.data.dataset import read_records

    dataset = run_dir / "dataset"
    described = read_json(dataset / "metadata.json", "dataset metadata").get("labeler") or {"name": "rule"}
    out = {"labeler": described.get("name"), "labeler_weights_sha256": described.get("weights_sha256"),
           "expert_file": None, "labels_vs_expert": None, "answers_vs_expert": None}
    file = _expert_file(dataset, expert)
    if file is None:
        return out
    labels = read_expert(file)
    records = [r for r in read_records(dataset, split) if r["sample_token"] in labels]
    if expert is not None and not records:
        raise UserError(f"--expert {expert}: no {split} sample of {dataset} has an expert label")
    answers = _answer_actions(scored_dir / "eval" / f"{row.get('stage')}_answers.jsonl") if row.get("stage") else {}
    truth, ours, asked, said = [], [], [], []  # asked / said: the intervals of the answered samples
    for r in records:
        pairs = labels[r["sample_token"]].pairs()
        answered = r["sample_token"] in answers
        for k, m in enumerate(r["meta_actions_mask"]):
            if m:
                truth.append(pairs[k])
                ours.append(r["meta_actions"][k])
                if answered:
                    asked.append(pairs[k])
                    said.append(answers[r["sample_token"]][k] if answers[r["sample_token"]] else None)
    out["expert_file"] = str(file)
    out["labels_vs_expert"] = _heads(agreement(ours, truth)) if truth else None
    out["answers_vs_expert"] = _heads(agreement(said, asked)) if asked else None
    return out


def _heads(scores: dict) -> dict:
    return {head: scores[head]["accuracy"] for head, _ in HEADS} | {"intervals": scores["lateral"]["n"]}


def add_expert_scores(out: Path, rows: dict, split: str, expert: Path | None) -> None:
    """Every (trained or reused) row gains :func:`expert_scores` of its run."""
    for name, row in rows.items():
        run = Path(out) / "runs" / name
        if (run / "dataset" / "metadata.json").is_file():
            row.update(expert_scores(run, Path(out) / row.get("run", f"runs/{name}"), row, split, expert))


def labeler_markdown(result: dict) -> list[str]:
    """The Table 7 layout of a labeler ablation, from a blank line on (nothing for other ablations)."""
    from llavida_core.evaluation.report import md_code

    rows = {n: r for n, r in result["ablations"].items() if "labels_vs_expert" in r}
    if not result.get("settings", {}).get("labelers") or not rows:
        return []

    def pct(block, head):
        return "—" if not block else f"{block[head]:.1f}"

    def l2(r, what):
        vals = [(r.get(p) or {}).get(what, {}).get("avg") for p in ("stp3", "uniad")]
        return "/".join("—" if v is None else f"{v:.2f}" for v in vals)

    lines = ["", "## Meta-action labelers (paper Table 7; S = ST-P3, U = UniAD)", "",
             "| Labeler | L2 (S/U) (m) | CR (S/U) (%) | labels vs expert lat / lon (%) | answers vs expert lat / lon "
             "(%) |", "|---|---|---|---|---|"]
    for name, r in rows.items():
        lab, ans = r["labels_vs_expert"], r["answers_vs_expert"]
        lines.append(f"| {name} | {l2(r, 'l2')} | {l2(r, 'collision')} | {pct(lab, 'lateral')} / "
                     f"{pct(lab, 'longitudinal')} | {pct(ans, 'lateral')} / {pct(ans, 'longitudinal')} |")
    expert = next((r["expert_file"] for r in rows.values() if r.get("expert_file")), None)
    lines += ["", f"Expert labels: {md_code(expert)} (the evaluated split's fully observed 1-s intervals)." if expert
              else "No expert labels found (give --expert FILE): the accuracy columns are empty."]
    return lines
