"""The stages of ``llavida train`` wired onto the :class:`~llavida_core.training.pipeline.Pipeline`,
and the :class:`Runtime` they share (registry, backbone, dataset, loaded models)."""

from __future__ import annotations

from pathlib import Path

from llavida_core.config import RunConfig
from llavida_core.errors import UserError
from llavida_core.io import write_json
from llavida_core.training.pipeline import Context, Pipeline, StageFn, is_main

EVAL_VARIANT = "perception_eval"  # RUN/dataset/<this>: the eval split built with eval.perception


def check_model_source(cfg: RunConfig, backbone) -> None:
    """Check ``cfg.model`` before any stage runs, and store it absolute (UserError, one line, exit 2)."""
    if cfg.model is None:
        return
    try:
        cfg.model = backbone.check_source(cfg.model)
    except UserError as err:
        raise UserError(f"--model: {err}") from None


def check_run(cfg: RunConfig, registry) -> None:
    """What ``llavida train`` (and each run of ``compare`` / ``ablate``) checks before any stage starts: one
    line, exit 2, nothing written."""
    from llavida_core.modelio.saved import backbone_of
    from llavida_core.reward import compose

    if cfg.backbone is None:  # a model llavida saved names its backbone (another one: check_model_type refuses)
        cfg.backbone = backbone_of(cfg.model, None)
    if cfg.backbone is None:
        raise UserError("--backbone is required (or `backbone:` in --config)")
    if cfg.preset is None and cfg.model is None:
        raise UserError("give --preset test|tiny or --model PATH")
    backbone = registry.backbone(cfg.backbone)
    check_model_source(cfg, backbone)
    registry.backbone_options(backbone, cfg.backbone_options)  # bad options, an unknown tiler
    check_reporters(cfg)
    check_finetune(cfg)
    compose(registry, cfg.rewards, cfg.tpo.reward)  # unknown names, bad options
    registry.perception(cfg.eval.perception.partition(":")[0])
    registry.labeler(cfg.data.options.labeler.name, cfg.data.options.labeler_options())  # unknown, bad options
    if cfg.data.dataroot is not None and not Path(cfg.data.dataroot).is_dir():
        raise UserError(f"--dataroot not found: {cfg.data.dataroot}")


# report_to name -> the packages transformers looks for (any one of them will do)
REPORTER_PACKAGES = {"tensorboard": ("tensorboard", "tensorboardX"), "wandb": ("wandb",), "mlflow": ("mlflow",),
                     "comet_ml": ("comet_ml",), "neptune": ("neptune",), "clearml": ("clearml",),
                     "dvclive": ("dvclive",), "azure_ml": ("azureml",), "codecarbon": ("codecarbon",),
                     "dagshub": ("dagshub",), "flyte": ("flytekit",), "swanlab": ("swanlab",), "trackio": ("trackio",)}


def check_finetune(cfg: RunConfig) -> None:
    """``finetune: qlora`` can run here (a --model checkpoint, bitsandbytes, a CUDA GPU), before any stage."""
    import importlib.util

    if cfg.sft.finetune != "qlora":
        return
    if cfg.model is None:
        raise UserError("sft.finetune qlora needs --model (a checkpoint to load in 4 bits), not a preset")
    if importlib.util.find_spec("bitsandbytes") is None:
        raise UserError("sft.finetune qlora needs the bitsandbytes package (pip install bitsandbytes)")
    import torch

    if not torch.cuda.is_available():
        raise UserError("sft.finetune qlora: bitsandbytes 4-bit training needs a CUDA GPU and this machine has "
                        "none; use finetune lora")


def check_reporters(cfg: RunConfig) -> None:
    """Every ``report_to`` logger's package is installed (one line before any stage runs, not at SFT)."""
    import importlib.util

    for name in dict.fromkeys([*cfg.sft.report_to, *cfg.tpo.report_to, *cfg.grpo.report_to]):
        packages = REPORTER_PACKAGES.get(name, ())
        if packages and not any(importlib.util.find_spec(p) for p in packages):
            hint = " (pip install 'llavida[loggers]')" if name in ("tensorboard", "wandb", "mlflow") else ""
            raise UserError(f"report_to {name}: the {' or '.join(packages)} package is not installed{hint}")


class Runtime:
    """What stages share within one invocation; everything is loaded lazily."""

    def __init__(self, ctx: Context, registry, *, callbacks: dict | None = None):
        self.ctx = ctx
        self.registry = registry
        self.config: RunConfig = ctx.config
        self.backbone = registry.backbone(self.config.backbone)
        self.backbone_options = registry.backbone_options(self.backbone, self.config.backbone_options)
        self._callbacks = callbacks or {}
        self._dataset = None
        self._samples: dict = {}

    # ---------------------------------------------------------------- data
    def dataset(self):
        from llavida_core.data.dataset import Dataset

        if self._dataset is None:
            self._dataset = Dataset(self.ctx.final("build"))
        return self._dataset

    def eval_dataset(self):
        """The dataset the eval stage scores: the perception variant when one was built, else the main one."""
        from llavida_core.data.dataset import Dataset

        variant = self.ctx.final("build") / EVAL_VARIANT
        return Dataset(variant) if variant.is_dir() else self.dataset()

    def samples(self, split: str, limit: int | None = None, *, evaluation: bool = False, subset: str = "first"):
        """A split's samples in record order; ``limit`` keeps the first N (``subset="first"``) or N spread
        evenly over the split (``"spread"``: every scene, not the first few, when records go scene by scene)."""
        from llavida_core.modelio.samples import load_samples, pick

        ds = self.eval_dataset() if evaluation else self.dataset()
        if not ds.has_split(split):
            return []
        key = (split, evaluation)
        if key not in self._samples:
            self._samples[key] = load_samples(ds, split)
        return pick(self._samples[key], limit, subset)

    # ---------------------------------------------------------------- models
    def initial_model(self):
        cfg = self.config
        if cfg.preset is not None:
            return self.backbone.preset(cfg.preset, seed=cfg.seed, options=self.backbone_options)
        if cfg.sft.finetune == "qlora":
            return self.backbone.load(cfg.model, self.backbone_options, quantization="nf4")
        return self.backbone.load(cfg.model, self.backbone_options)

    def save_dtype(self) -> str | None:
        """dtype of the models the stages save: the ``save_dtype`` option, or with ``auto`` the ``--model``
        checkpoint's own (a bf16 checkpoint trained in float32 is saved in bf16); None keeps them as trained."""
        from llavida_core.backbones.loading import checkpoint_dtype

        chosen = self.backbone_options.save_dtype
        if chosen != "auto":
            return chosen
        return checkpoint_dtype(self.config.model) if self.config.model is not None else None

    def base_model_dir(self, loaded, work: Path):
        """Where LoRA checkpoints find their base weights (None for full fine-tuning)."""
        if self.config.sft.finetune == "full":
            return None
        if self.config.model is not None:
            return Path(self.config.model)
        base = work / "base"
        if is_main() and not (base / "config.json").is_file():
            loaded.save(base)
        return base

    def load_stage_model(self, stage: str):
        from llavida_core.modelio.saved import check_digests, check_options

        model_dir = self.ctx.final(stage) / "model"
        if not model_dir.is_dir():
            raise UserError(f"{model_dir} not found: run the {stage} stage first")
        check_options(model_dir, self.dataset().options)
        check_digests(model_dir)
        return self.backbone.load(str(model_dir), self.backbone_options)

    def train_and_save(self, trainer, trainer_dir: Path, policy, stage: str, extra: dict) -> dict | None:
        """``trainer.train()`` (resuming from the last complete checkpoint), then, on the main process, the
        policy saved as ``<stage>/model``; returns ``{"result", "resume", "seconds"}`` (None off the main one)."""
        import time

        from llavida_core.modelio import saved
        from llavida_core.training import trainers

        t0 = time.perf_counter()
        result, resume = trainers.train(trainer, trainer_dir)
        seconds = time.perf_counter() - t0
        if not is_main():
            return None
        saved.save_model(policy, self.ctx.work / "model", backbone=self.backbone.name,
                         data_options=self.dataset().options, stage=stage, extra=extra, dtype=self.save_dtype())
        return {"result": result, "resume": resume, "seconds": seconds}

    def reward(self):
        """The run's composed reward (``rewards``, or ``tpo.reward`` alone): TPO's ranking, GRPO's objective."""
        from llavida_core.reward import compose

        return compose(self.registry, self.config.rewards, self.config.tpo.reward)

    def selection_reward(self):
        """SFT checkpoint selection's distance: ``tpo.reward`` alone (the paper's val L2 by default)."""
        from llavida_core.reward import compose

        return compose(self.registry, [], self.config.tpo.reward)

    def targets(self, split: str, samples: list, reward) -> list:
        """Each sample's reward :class:`~llavida_core.reward.Target`, with its GT occupancy when ``reward``
        needs it (read from the dataset's ``gt/<split>.npz``)."""
        maps = self.sample_maps(split, samples, reward) if reward.needs_map else [None] * len(samples)
        if not reward.needs_occupancy:
            return [s.target(None, m) for s, m in zip(samples, maps)]
        from llavida_core.evaluation.groundtruth import load_gt

        gt = load_gt(self.dataset().root, split=split)
        index = gt.index()
        missing = next((s.token for s in samples if s.token not in index), None)
        if missing is not None:
            raise UserError(f"{self.dataset().root}/gt/{split}.npz: no GT for sample {missing}")
        return [s.target({p: occ[index[s.token]] for p, occ in gt.occ.items()}, m) for s, m in zip(samples, maps)]

    def sample_maps(self, split: str, samples: list, reward) -> list:
        """Each sample's :class:`~llavida_core.evaluation.map_metrics.SampleMap` (None where it has no map)."""
        from llavida_core.evaluation.map_gt import load_map_gt, map_path
        from llavida_core.evaluation.map_metrics import SampleMap

        root = self.dataset().root
        map_gt = load_map_gt(root, split, [s.token for s in samples])
        if map_gt is None:
            raise UserError(f"rewards {', '.join(reward.names)}: {map_path(root, split)} does not exist (the dataset "
                            f"was built without a map expansion); drop the map rewards or add maps/expansion")
        return [SampleMap.of(map_gt, i) if map_gt.has_map[i] else None for i in range(len(samples))]

    def callbacks(self, stage: str) -> list:
        return list(self._callbacks.get(stage, ()))


def synthetic_root(ctx: Context) -> Path:
    """``RUN/synthetic``: synthesised in llavida's own ``RUN/.partial/synthetic``, renamed when complete; a
    ``RUN/synthetic`` without the marker is not llavida's and is refused, never replaced."""
    from llavida_core.paths import remove_own_tree
    from llavida_core.training.pipeline import MARKER, SYNTHETIC_DIR, check_replaceable

    root = ctx.run_dir / SYNTHETIC_DIR
    if (root / MARKER).is_file():
        return root
    check_replaceable(root)
    from llavida_core.data.synth import synthesize

    syn, stage = ctx.config.data.synthetic, ctx.run_dir / ".partial" / SYNTHETIC_DIR
    remove_own_tree(stage, "partial synthetic folder")
    summary = synthesize(stage, scenes=syn.scenes, version=ctx.config.data.version, seed=syn.seed,
                         density=syn.density, image_size=tuple(syn.image_size), progress=True,
                         render_cameras=("CAM_FRONT",) if syn.render == "front" else None)
    write_json(stage / MARKER, {"synthesize": {k: summary[k] for k in ("version", "seed", "density", "splits")}})
    check_replaceable(root)
    stage.rename(root)
    return root


def run_build(ctx: Context, registry) -> None:
    """Synthetic nuScenes (when no dataroot is given) + the NuScenes-TP dataset directory. It needs the registry
    only (perception, labelers), not a :class:`Runtime`: a build-only run has no backbone."""
    from llavida_core.data.builder import build_dataset

    cfg = ctx.config
    dataroot = cfg.data.dataroot
    if dataroot is None:
        dataroot = synthetic_root(ctx)
    elif not Path(dataroot).is_dir():
        raise UserError(f"--dataroot not found: {dataroot}")
    options = cfg.data.options  # validated with the config, before anything was written
    summary = build_dataset(dataroot, cfg.data.version, ctx.work, split="all", options=options,
                            overwrite=True, registry=registry)
    if cfg.eval.perception != "gt":  # the evaluation variant: same prompts, objects from the detector
        variant = options.model_copy(update={"perception": cfg.eval.perception,
                                             "perception_options": dict(cfg.eval.perception_options)})
        summary["perception_eval"] = build_dataset(dataroot, cfg.data.version, ctx.work / EVAL_VARIANT,
                                                   split=cfg.eval.split, options=variant, overwrite=True,
                                                   registry=registry)
    write_json(ctx.work / "build_summary.json", summary)


def build_stage(registry) -> StageFn:
    """The build stage as a pipeline stage function (``llavida train``'s, and a shared build-only run's)."""
    from functools import partial

    return partial(run_build, registry=registry)


def make_pipeline(run_dir, config: RunConfig, registry, *, callbacks: dict | None = None) -> Pipeline:
    from llavida_core.training.eval_stage import run_eval
    from llavida_core.training.grpo import run_grpo
    from llavida_core.training.sft import run_sft
    from llavida_core.training.tpo import run_pairs, run_tpo

    pipeline = Pipeline(run_dir, config, {"build": build_stage(registry), "sft": run_sft, "pairs": run_pairs,
                                          "tpo": run_tpo, "grpo": run_grpo, "eval": run_eval})
    pipeline.ctx.runtime = Runtime(pipeline.ctx, registry, callbacks=callbacks)
    return pipeline


def run_recipe(run_dir, cfg: RunConfig, registry, names, *, callbacks=None) -> dict:
    """The stages ``names`` of ``llavida train`` in ``run_dir`` (progress on stderr from the main process;
    transformers' per-load bars and known noisy warnings off: ``llavida_core/console.py``)."""
    import sys

    from llavida_core.console import quiet_libraries

    def log(msg: str) -> None:
        if is_main():
            print(msg, file=sys.stderr, flush=True)

    pipeline = make_pipeline(Path(run_dir), cfg, registry, callbacks=callbacks)
    with quiet_libraries():
        return pipeline.run(names, log=log)
