"""``llavida compare`` (paper Table 4) and ``llavida ablate`` (Table 2): the recipe of ``llavida train`` run
once per backbone / per dataset ablation, and one table + plot over the runs.

Layout of ``OUT``:

* ``OUT/data/``: the shared data, a ``build``-only run directory (``config.yaml``, ``synthetic/``,
  ``dataset/``) whose config holds only what the build depends on (``data``, ``seed``).
* ``OUT/runs/<name>/``: one ordinary ``llavida train`` run directory per backbone / ablation. When a run's
  data config equals the shared one (every backbone of a compare; the ``full`` ablation), its ``dataset``
  is a relative symlink to ``../../data/dataset``; the other ablations link ``synthetic`` (the synthetic
  nuScenes root, when no dataroot is given) and build their own dataset from it.
* ``OUT/runs/<name>/timings.json``: wall seconds of each stage this command ran (so a resumed compare still
  reports ``train_s``); ``OUT/runs/<name>/measure.json``: parameter count and latency of the scored model.
* ``OUT/comparison.{json,md,png}`` / ``OUT/ablation.{json,md,png}``.

An ablation whose built dataset equals an earlier run's record for record (e.g. ``no_reasoning`` when every
answer is direct and the instruction names no reasoning) is not trained: its row repeats that run's numbers,
marked ``same_data_as``.

Resuming is the pipeline's: a complete stage is skipped, a complete measurement is reused.
"""

from __future__ import annotations

import importlib
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from llavida_core.config import RunConfig, resolve
from llavida_core.errors import UserError
from llavida_core.experiments_intervals import intervals
from llavida_core.experiments_report import COMPONENTS, STAGE_TITLES
from llavida_core.io import read_json, write_json

TABLE4_BACKBONES = ("llava_next", "qwen25vl", "internvl")
ABLATIONS = {"full": None, **{f"no_{c}": c for c in COMPONENTS}}
OBJECTIVES = {"tpo": ("pairs", "tpo"), "grpo": ("grpo",)}  # the stages of each RL objective (--objectives)


def train_stages(stage: str | None) -> tuple[str, ...]:
    """The stages whose wall time is a model's ``train_s``: SFT, plus its objective's (TPO's sampling, pairs,
    is part of TPO)."""
    return ("sft", *OBJECTIVES.get(stage, ()))
DEFAULT_LATENCY_SAMPLES = 8


@dataclass
class RunSpec:
    name: str
    config: RunConfig


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ---------------------------------------------------------------- arguments
def parse_names(text: str | None, flag: str) -> list[str]:
    names = [s.strip() for s in (text or "").split(",") if s.strip()]
    if not names:
        raise UserError(f"{flag}: give at least one name")
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup:
        raise UserError(f"{flag}: {dup!r} given twice")
    return names


def parse_models(values: list[str] | None) -> dict[str, str]:
    """``--models a=PATH,b=PATH`` (or repeated) -> ``{a: PATH, b: PATH}``."""
    out: dict[str, str] = {}
    for value in values or []:
        for pair in (p.strip() for p in value.split(",")):
            if not pair:
                continue
            name, sep, path = pair.partition("=")
            if not sep or not name.strip() or not path.strip():
                raise UserError(f"--models: expected NAME=PATH, got {pair!r}")
            if name.strip() in out:
                raise UserError(f"--models: {name.strip()!r} given twice")
            out[name.strip()] = path.strip()
    return out


def objective_stages(text: str | None, stages: str | None) -> tuple[list[str] | None, list[str] | None]:
    """``--objectives tpo,grpo``: (objectives, the stages that run them all from one SFT model), or (None, None)."""
    if text is None:
        return None, None
    if stages is not None:
        raise UserError("give either --objectives or --stages, not both")
    names = parse_names(text, "--objectives")
    bad = [n for n in names if n not in OBJECTIVES]
    if bad:
        raise UserError(f"--objectives: unknown objective {bad[0]!r}; known: {', '.join(OBJECTIVES)}")
    names = [n for n in OBJECTIVES if n in names]
    return names, ["build", "sft", *[st for n in names for st in OBJECTIVES[n]], "eval"]


def parse_ablations(text: str | None) -> list[str]:
    names = parse_names(text, "--ablations") if text is not None else list(ABLATIONS)
    bad = [n for n in names if n not in ABLATIONS]
    if bad:
        raise UserError(f"--ablations: unknown ablation {bad[0]!r}; known: {', '.join(ABLATIONS)}")
    return [n for n in ABLATIONS if n in names]  # Table 2's order, full first


def ablation_override(name: str) -> dict:
    """The ``data.options`` override of an ablation (the dataset builder's ``Ablations`` switch)."""
    part = ABLATIONS[name]
    return {} if part is None else {"options": {"prompt": {"ablations": {part: False}}}}


def data_override(dataroot: str | None, version: str | None) -> dict:
    data: dict = {}
    if dataroot is not None:
        data["dataroot"] = str(Path(dataroot).resolve())
    if version is not None:
        data["version"] = version
    return data


def _resolve(*, backbone, preset, model, seed, data, config_file, profile) -> RunConfig:
    overrides = {"backbone": backbone, "preset": preset, "model": model, "seed": seed}
    if data:
        overrides["data"] = data
    return resolve(file=config_file, overrides=overrides, profile=profile)


def check_config(cfg: RunConfig, registry) -> None:
    """What ``llavida train`` checks before it starts, for one run (UserError, exit 2)."""
    from llavida_core.training.stages import check_run

    if cfg.preset is None and cfg.model is None:
        raise UserError("give --preset test|tiny or a model path (--models NAME=PATH / --model PATH)")
    check_run(cfg, registry)


def compare_specs(registry, *, backbones: str | None, preset: str | None, models: dict[str, str],
                  seed=None, data=None, config_file=None, profile=None) -> list[RunSpec]:
    if preset is not None and models:
        raise UserError("give either --preset or --models, not both")
    if preset is not None and preset not in ("test", "tiny"):
        raise UserError(f"--preset must be test or tiny, not {preset!r}")
    names = parse_names(backbones, "--backbones") if backbones is not None else list(models or TABLE4_BACKBONES)
    for name in names:
        registry.backbone(name)  # unknown: one line listing the known ones
    if models:
        unused = [m for m in models if m not in names]
        if unused:
            raise UserError(f"--models: {unused[0]!r} is not in --backbones")
        missing = [n for n in names if n not in models]
        if missing:
            raise UserError(f"--models: no model for backbone {missing[0]!r} (give {missing[0]}=PATH)")
    specs = [RunSpec(n, _resolve(backbone=n, preset=preset, model=models.get(n), seed=seed, data=data,
                                 config_file=config_file, profile=profile)) for n in names]
    for s in specs:
        check_config(s.config, registry)
    return specs


def ablate_specs(registry, *, backbone: str | None, ablations: list[str], preset: str | None,
                 model: str | None, seed=None, data=None, config_file=None,
                 profile=None, overrides: dict[str, dict] | None = None) -> tuple[list[RunSpec], RunConfig]:
    """The runs of the named ablations, and the ``full`` config (whose dataset is the shared one).
    ``overrides`` (the labeler axis, ``experiments_labelers.py``): rows of these names and ``data`` overrides
    instead of ``ablations``."""
    from llavida_core.config import deep_merge

    if preset is not None and model is not None:
        raise UserError("give either --preset or --model, not both")
    if preset is not None and preset not in ("test", "tiny"):
        raise UserError(f"--preset must be test or tiny, not {preset!r}")
    from llavida_core.modelio.saved import backbone_of

    backbone = backbone_of(model, backbone)  # a model llavida saved names its backbone
    if backbone is None:
        raise UserError("--backbone is required")
    registry.backbone(backbone)
    rows = overrides if overrides is not None else {a: ablation_override(a) for a in ablations}
    specs = [RunSpec(a, _resolve(backbone=backbone, preset=preset, model=model, seed=seed,
                                 data=deep_merge(data or {}, rows.get(a, {})), config_file=config_file,
                                 profile=profile)) for a in [*rows, "full"]]
    for s in specs:
        check_config(s.config, registry)
    return specs[:-1], specs[-1].config


# ---------------------------------------------------------------- shared data
def data_config(cfg: RunConfig) -> RunConfig:
    """The config of the shared ``build``-only run: the runs' recipe without a model (the build reads ``data``,
    ``seed`` and ``eval.perception``; the rest is equal across the runs anyway)."""
    return cfg.model_copy(update={"backbone": None, "preset": None, "model": None, "backbone_options": {}})


def build_shared_data(out: Path, cfg: RunConfig, registry) -> Path:
    """``OUT/data``: the build stage of ``llavida train`` in a run directory of its own."""
    from llavida_core.training.pipeline import Pipeline
    from llavida_core.training.stages import build_stage

    shared = out / "data"
    pipeline = Pipeline(shared, data_config(cfg), {"build": build_stage(registry)}, distributed=())
    pipeline.run(["build"], log=log)
    return shared


def _same_data(a: RunConfig, b: RunConfig) -> bool:
    """Would the build stage of ``a`` write what the one of ``b`` wrote?"""
    from llavida_core.training.pipeline import config_digest

    da, db = a.to_dict(), b.to_dict()
    return config_digest(a, "build") == config_digest(b, "build") and \
        all(da[k] == db[k] for k in ("data", "seed", "eval"))


def link_shared(run_dir: Path, shared: Path, cfg: RunConfig, shared_cfg: RunConfig) -> str | None:
    """Point a run at the shared dataset (same data config) or synthetic root; returns what was linked."""
    import os

    run_dir.mkdir(parents=True, exist_ok=True)
    if _same_data(cfg, shared_cfg):
        name = "dataset"
    elif cfg.data.dataroot is None and shared_cfg.data.dataroot is None \
            and cfg.data.synthetic == shared_cfg.data.synthetic and cfg.data.version == shared_cfg.data.version:
        name = "synthetic"  # run_build skips synthesis when RUN/synthetic/COMPLETE exists
    else:
        return None
    target, link = shared / name, run_dir / name
    if not (target / "COMPLETE").is_file() or link.exists() or link.is_symlink():
        return None
    os.symlink(os.path.relpath(target, run_dir), link, target_is_directory=True)
    return name


def data_digest(dataset_dir: Path) -> str:
    """What a model sees of a dataset: the image root and every record's token and conversation, per split."""
    import hashlib
    import json

    from llavida_core.data.dataset import read_records

    meta = read_json(dataset_dir / "metadata.json", "dataset metadata")
    h = hashlib.sha256(str(Path(meta.get("dataroot", "")).resolve()).encode())
    for split in sorted(meta.get("splits", {})):
        for r in read_records(dataset_dir, split):
            h.update(json.dumps([split, r.get("sample_token"), r.get("conversations")], sort_keys=True).encode())
    return h.hexdigest()


def built_digest(run_dir: Path, cfg: RunConfig, registry, names: list[str]) -> str | None:
    """The digest of the run's dataset, building it first when ``build`` is among the stages."""
    if not (run_dir / "dataset" / "COMPLETE").is_file():
        if "build" not in names:
            return None
        run_one(run_dir, cfg, registry, ["build"])
    return data_digest(run_dir / "dataset")


def twin_row(row: dict, twin: str) -> dict:
    """The row of a run not trained because its data equals ``twin``'s: the twin's numbers, no cost of its own."""
    return {**row, "same_data_as": twin, "train_s": None, "train_s_by_stage": {}}


# ---------------------------------------------------------------- one run
def run_one(run_dir: Path, cfg: RunConfig, registry, names: list[str]) -> dict[str, str]:
    """``llavida train``'s run function, one stage at a time, timing each stage it runs."""
    from llavida_core.training.stages import run_recipe as train_run

    path = run_dir / "timings.json"
    status: dict[str, str] = {}
    for name in names:
        t0 = time.perf_counter()
        status.update(train_run(run_dir, cfg, registry, [name]))
        if status[name] == "done":
            timings = read_json(path) if path.is_file() else {}
            timings[name] = round(time.perf_counter() - t0, 2)
            write_json(path, timings)
    return status


def train_seconds(run_dir: Path, stages) -> tuple[float | None, dict]:
    """Wall seconds of the training ``stages`` (:func:`train_stages`): this command's own timings, else the
    stages' train summaries (Trainer time only, for runs made by ``llavida train``)."""
    timings = read_json(run_dir / "timings.json") if (run_dir / "timings.json").is_file() else {}
    by_stage = {}
    for stage in stages:
        if not (run_dir / stage / "COMPLETE").is_file():
            continue
        if stage in timings:
            by_stage[stage] = timings[stage]
        elif (run_dir / stage / "train_summary.json").is_file():
            seconds = read_json(run_dir / stage / "train_summary.json").get("seconds")
            if seconds is not None:
                by_stage[stage] = seconds
    return (round(sum(by_stage.values()), 2) if by_stage else None), by_stage


SCORED_ORDER = ("tpo", "grpo", "sft")  # the final model of a run: TPO's (the paper's), else GRPO's, else SFT's


def scored_stage(run_dir: Path) -> str | None:
    """The stage whose numbers the table shows: TPO's when the eval report has them, else GRPO's, else SFT's."""
    path = run_dir / "eval" / "report.json"
    if path.is_file():
        stages = read_json(path).get("stages", {})
        return next((s for s in SCORED_ORDER if s in stages), None)
    return next((s for s in SCORED_ORDER if (run_dir / s / "COMPLETE").is_file()), None)


def measure(run_dir: Path, cfg: RunConfig, registry, stage: str, samples: int, name: str = "measure.json") -> dict:
    """Parameters of ``RUN/<stage>/model`` and its median greedy per-sample latency (``RUN/<name>``).

    The eval stage batches its answers and records no timings, so this times ``samples`` val prompts one at
    a time with the eval settings (greedy, ``eval.max_new_tokens``, direct prefill as configured, no prefix
    KV cache) through ``llavida predict``'s timed generation, after one warm-up prediction.
    """
    from llavida_core.training.pipeline import Context, config_digest
    from llavida_core.training.stages import Runtime

    path = run_dir / name
    # the stage's marker time: a stage redone (deleted, retrained) is measured again
    key = {"stage": stage, "config": config_digest(cfg, "eval"), "latency_samples": samples,
           "model_time_ns": (run_dir / stage / "COMPLETE").stat().st_mtime_ns}
    if path.is_file():
        old = read_json(path)
        if all(old.get(k) == v for k, v in key.items()):
            return old
    rt = Runtime(Context(run_dir, cfg), registry)
    loaded = rt.load_stage_model(stage)
    result = {**key, "parameters": int(sum(p.numel() for p in loaded.model.parameters())), "latency": None}
    rows = (rt.samples(cfg.eval.split, evaluation=True) or rt.samples("train"))[:samples]
    if rows:
        from llavida_core.inference.predict import PredictOptions, predict

        opts = PredictOptions(mode="direct" if cfg.eval.direct_prefill else "full", kv_cache=False,
                              batch_size=1, max_new_tokens=cfg.eval.max_new_tokens)
        predict(loaded, rows[:1], opts, progress=False)  # warm-up (allocations, kernels)
        timed = predict(loaded, rows, opts)
        med = statistics.median
        result["latency"] = {
            "median_ms": round(med(r["prefill_ms"] + r["rollout_ms"] for r in timed), 3),
            "prefill_ms": round(med(r["prefill_ms"] for r in timed), 3),
            "rollout_ms": round(med(r["rollout_ms"] for r in timed), 3),
            "output_tokens": med(r["output_tokens"] for r in timed), "samples": len(timed),
            "mode": opts.mode, "device": str(next(loaded.model.parameters()).device)}
    write_json(path, result)
    return result


def _coverage(out: dict) -> dict:
    cov = dict(out.get("coverage") or {})
    cov.pop("unparsed_tokens", None)
    cov["scored"] = (out.get("uniad") or out.get("stp3") or {}).get("num_samples", 0)
    return cov


def summarize(run_dir: Path, out_dir: Path, measured: dict | None, stage: str | None) -> dict:
    """One row of the comparison: the evaluator's blocks of the scored stage and the costs of its model (the
    wall time of :func:`train_stages`)."""
    report_path = run_dir / "eval" / "report.json"
    report = read_json(report_path) if report_path.is_file() else {}
    block = report.get("stages", {}).get(stage, {}) if stage else {}
    train_s, by_stage = train_seconds(run_dir, train_stages(stage))
    latency = (measured or {}).get("latency")
    return {"stage": stage, "stp3": block.get("stp3"), "uniad": block.get("uniad"),
            "coverage": _coverage(block) if block else None,
            "parameters": (measured or {}).get("parameters"), "train_s": train_s, "train_s_by_stage": by_stage,
            "latency_ms": latency["median_ms"] if latency else None, "latency": latency,
            "run": run_dir.relative_to(out_dir).as_posix()}


def baselines_of(run_dir: Path) -> dict:
    path = run_dir / "eval" / "report.json"
    if not path.is_file():
        return {}
    return {k: {"stp3": v.get("stp3"), "uniad": v.get("uniad")}
            for k, v in read_json(path).get("baselines", {}).items()}


# ---------------------------------------------------------------- the experiment
def objective_rows(run_dir: Path, out: Path, cfg: RunConfig, registry, name: str, objectives: list[str],
                   latency_samples: int) -> dict:
    """``--objectives``: one row per model of the run, SFT then each objective's, all from the same SFT model;
    each row's train_s covers SFT and that objective's stages only."""
    rows = {}
    for stage in ("sft", *objectives):
        if not (run_dir / stage / "COMPLETE").is_file():
            continue
        measured = measure(run_dir, cfg, registry, stage, latency_samples, name=f"measure_{stage}.json")
        rows[f"{name} / {STAGE_TITLES[stage]}"] = summarize(run_dir, out, measured, stage)
    return rows


def run_experiment(out: Path, specs: list[RunSpec], registry, names: list[str], *,
                   latency_samples: int = DEFAULT_LATENCY_SAMPLES, shared_cfg: RunConfig | None = None,
                   reuse_same_data: bool = False, objectives: list[str] | None = None) -> dict:
    """Run every spec in ``OUT/runs/<name>/`` (resumable); returns ``{name: row}`` in spec order.

    ``reuse_same_data`` (ablate: the specs differ in their data only): a spec whose dataset equals an earlier
    spec's is not trained and gets that spec's row. ``objectives``: rows ``"<name> / <stage title>"`` for
    SFT and each objective's model of one run (:func:`objective_rows`)."""
    from tqdm.auto import tqdm

    out = Path(out)
    if shared_cfg is not None and not any(
            _same_data(s.config, shared_cfg) or (s.config.data.dataroot is None and shared_cfg.data.dataroot is None)
            for s in specs):
        shared_cfg = None  # nothing to share (e.g. ablations of a real dataroot without ``full``)
    shared = None
    if shared_cfg is not None and "build" in names:
        shared = build_shared_data(out, shared_cfg, registry)
    elif shared_cfg is not None and (out / "data" / "config.yaml").is_file():
        shared = out / "data"
    for module in ("sft", "tpo", "eval_stage"):  # so the first run's train_s does not pay the imports
        importlib.import_module(f"llavida_core.training.{module}")
    rows, digests = {}, {}
    for spec in tqdm(specs, desc="runs", unit="run", disable=None, file=sys.stderr):
        run_dir = out / "runs" / spec.name
        log(f"== {spec.name}: {run_dir}")
        if shared is not None:
            linked = link_shared(run_dir, shared, spec.config, shared_cfg)
            if linked:
                log(f"[{spec.name}] {linked} -> {shared / linked} (shared)")
        digest = built_digest(run_dir, spec.config, registry, names) if reuse_same_data else None
        twin = next((n for n, d in digests.items() if digest is not None and d == digest), None)
        if twin is not None:
            log(f"[{spec.name}] its dataset equals {twin}'s record for record: not trained, {twin}'s row reused")
            rows[spec.name] = twin_row(rows[twin], twin)
            continue
        if digest is not None:
            digests[spec.name] = digest
        status = run_one(run_dir, spec.config, registry, names)
        if all(v == "skipped" for v in status.values()):
            log(f"[{spec.name}] every stage complete, nothing trained")
        if objectives:
            rows.update(objective_rows(run_dir, out, spec.config, registry, spec.name, objectives, latency_samples))
            continue
        stage = scored_stage(run_dir)
        if stage == "sft" and (run_dir / "tpo" / "COMPLETE").is_file():
            log(f"warning: {run_dir / 'eval'} has no TPO scores (it ran before TPO); delete it to re-evaluate")
        measured = measure(run_dir, spec.config, registry, stage, latency_samples) if stage else None
        rows[spec.name] = summarize(run_dir, out, measured, stage)
    return rows


def settings(specs: list[RunSpec], names: list[str]) -> dict:
    cfg = specs[0].config
    return {"profile": cfg.profile, "preset": cfg.preset, "models": {s.name: s.config.model for s in specs}
            if cfg.model else None, "seed": cfg.seed, "stages": names, "eval_split": cfg.eval.split}


def compare(out, specs: list[RunSpec], registry, names: list[str], *,
            latency_samples: int = DEFAULT_LATENCY_SAMPLES, objectives: list[str] | None = None) -> dict:
    """``llavida compare``: writes ``OUT/comparison.json``, ``comparison.md``, ``comparison.png``.
    ``objectives`` (``--objectives tpo,grpo``): SFT and each objective's model per backbone, one run each."""
    from llavida_core.experiments_report import write_outputs

    out = Path(out)
    shared_cfg = specs[0].config if all(_same_data(s.config, specs[0].config) for s in specs) else None
    rows = run_experiment(out, specs, registry, names, latency_samples=latency_samples, shared_cfg=shared_cfg,
                          objectives=objectives)
    result = {"backbones": rows, "baselines": _first_baselines(out, specs), "settings": settings(specs, names)}
    if objectives:
        result["settings"]["objectives"] = objectives
    result["intervals"] = intervals([out], [rows], "compare", objectives=bool(objectives))
    write_outputs(out, "comparison", result, kind="compare")
    return result


def ablate(out, specs: list[RunSpec], full: RunConfig, registry, names: list[str], *,
           latency_samples: int = DEFAULT_LATENCY_SAMPLES, labelers: bool = False, expert=None) -> dict:
    """``llavida ablate``: writes ``OUT/ablation.json``, ``ablation.md``, ``ablation.png``. ``full``: the
    unablated config, whose dataset is the shared one (the other ablations share its synthetic root).
    ``labelers``: the rows are meta-action labelers, scored against the expert labels too (``expert``: the
    file, else the dataroot's; ``experiments_labelers.py``)."""
    from llavida_core.experiments_report import write_outputs

    out = Path(out)
    cfg = specs[0].config
    rows = run_experiment(out, specs, registry, names, latency_samples=latency_samples, shared_cfg=full,
                          reuse_same_data=True)
    for spec in specs:
        kept = spec.config.data.options.prompt.ablations
        rows[spec.name] = {"components": {c: getattr(kept, c) for c in COMPONENTS}, **rows[spec.name]}
    result = {"backbone": cfg.backbone, "ablations": rows, "baselines": _first_baselines(out, specs),
              "settings": settings(specs, names)}
    if labelers:
        from llavida_core.experiments_labelers import add_expert_scores

        add_expert_scores(out, rows, cfg.eval.split, expert)
        result["settings"]["labelers"] = [s.name for s in specs]
    result["intervals"] = intervals([out], [rows], "ablate")
    notes = label_side_notes(cfg, [s.name for s in specs], rows)
    for note in notes:
        log(f"note: {note}")
    write_outputs(out, "ablation", result, kind="ablate", notes=notes)
    return result


def label_side_notes(cfg: RunConfig, ablations: list[str], rows: dict | None = None) -> list[str]:
    """With direct answers only (the test and tiny profiles), no answer has reasoning or motion to drop."""
    ratio = cfg.data.options.direct_ratio
    twins = {n: r["same_data_as"] for n, r in (rows or {}).items() if r.get("same_data_as")}
    hit = [a for a in ablations if a in ("no_motion", "no_reasoning") and a not in twins]
    notes = []
    if hit and ratio >= 1.0:
        notes.append(f"data.options.direct_ratio = {ratio}: every answer is in the direct form (no <think>, no "
                     f"<prediction>), so removing them ({', '.join(hit)}) only changes the instruction text; set a "
                     f"lower direct_ratio in --config to ablate the labels.")
    if twins:
        listed = ", ".join(f"{n} = {t}" for n, t in twins.items())
        notes.append(f"{listed}: the same dataset record for record (nothing of it to remove with these options), "
                     "so not trained; the row repeats the other run's numbers.")
    return notes


def _first_baselines(out: Path, specs: list[RunSpec]) -> dict:
    """The baselines depend on the data only (not on the backbone or the prompt ablations)."""
    for spec in specs:
        found = baselines_of(out / "runs" / spec.name)
        if found:
            return found
    return {}

