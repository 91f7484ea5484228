"""Run configs of ``llavida train``: pydantic models (``extra="forbid"``), YAML in and YAML out.

A run config is resolved in layers: the paper's defaults (the field defaults below) < a named recipe
profile (``PROFILES``; ``--preset tiny`` selects ``demo``, ``--preset test`` selects ``test``) < the
user's ``--config run.yaml`` < the command-line flags. ``RUN/config.yaml`` holds the fully resolved
result, so a run can be repeated from it alone.
"""

from __future__ import annotations

import copy
import re
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from llavida_core.answer import MAX_COORD_M
from llavida_core.bounds import (
    MAX_BATCH,
    MAX_GLOBAL_BATCH,
    MAX_GROUP,
    MAX_LR,
    MAX_NEW_TOKENS,
    MAX_SAMPLES,
    MAX_SCENES,
    MAX_SEED,
    MAX_STEPS,
    MAX_TOKENS,
)
from llavida_core.data.options import BuildOptions, nest_v1
from llavida_core.errors import UserError, brief_repr

STAGES = ("build", "sft", "pairs", "tpo", "grpo", "eval")
# What `llavida train` runs without --stages: the paper's recipe (GRPO is opt-in: --stages build,sft,grpo,eval).
DEFAULT_STAGES = ("build", "sft", "pairs", "tpo", "eval")
SCHEMA_VERSION = 1


class _Strict(BaseModel):
    # allow_inf_nan=False: `lr_llm: .inf` passed and turned every weight into NaN while SFT "succeeded".
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


class SyntheticConfig(_Strict):
    """The built-in synthetic nuScenes used when no ``dataroot`` is given."""

    scenes: int = Field(10, ge=2, le=MAX_SCENES)
    density: int = Field(12, ge=0, le=500)  # agents near the ego per keyframe (synth-nuscenes' bound)
    # camera JPEG width, height (synth-nuscenes' bounds: 16x9 .. 1600x900)
    image_size: tuple[Annotated[int, Field(ge=16, le=1600)], Annotated[int, Field(ge=9, le=900)]] = (320, 180)
    seed: int = Field(0, ge=0, le=MAX_SEED)
    render: Literal["all", "front"] = "all"  # front: only CAM_FRONT is drawn, the others are blank


class DataConfig(_Strict):
    dataroot: str | None = None  # None: build the synthetic data
    version: str = "v1.0-mini"
    synthetic: SyntheticConfig = SyntheticConfig()
    # The dataset builder's options (data/options.py: prompt.layout, prompt.views, direct_ratio, ...), checked
    # here with the rest of the config. The defaults are the paper's.
    options: BuildOptions = BuildOptions()

    @model_validator(mode="after")
    def _rendered_views(self):
        # Six-view prompts on blank cameras would train silently on nothing.
        if self.dataroot is None and self.synthetic.render == "front" and self.options.prompt.views != "front":
            raise ValueError("data.synthetic.render front draws only CAM_FRONT, but data.options.prompt.views is "
                             f"{self.options.prompt.views!r}; set views: front or render: all")
        return self


class LoraConfig(_Strict):
    r: int = Field(16, ge=1, le=4096)
    alpha: int = Field(32, ge=1, le=65536)
    dropout: float = Field(0.05, ge=0, lt=1)
    target: str | None = None  # regex of module names; None = the backbone's ``module_keys.lora_target``


# transformers' SchedulerType values (5.27): a typo is refused with the config, not when SFT starts.
LR_SCHEDULERS = Literal["linear", "cosine", "cosine_with_restarts", "polynomial", "constant", "constant_with_warmup",
                        "inverse_sqrt", "reduce_lr_on_plateau", "cosine_with_min_lr", "cosine_warmup_with_min_lr",
                        "warmup_stable_decay"]
# transformers' report_to integrations (transformers.integrations.INTEGRATION_TO_CALLBACK, 5.27).
REPORTERS = Literal["azure_ml", "clearml", "codecarbon", "comet_ml", "dagshub", "dvclive", "flyte", "kubeflow",
                    "mlflow", "neptune", "swanlab", "tensorboard", "trackio", "wandb"]


class TrainCommon(_Strict):
    """What SFT and TPO share: optimisation, batching, checkpoints.

    The one schema of a stage: its ``TrainingArguments`` (``training/trainers.py``, ``STAGE_ARGUMENTS``) take
    the fields they share by name from here (``lr_vision``, ``lambda_weight``, ``beta``, ...), defaults
    included."""

    lr_llm: float = Field(5e-7, gt=0, le=MAX_LR)
    lr_vision: float = Field(5e-8, ge=0, le=MAX_LR)
    lr_projector: float | None = Field(None, ge=0, le=MAX_LR)  # None = lr_llm
    lr_scheduler: LR_SCHEDULERS = "cosine"
    warmup_ratio: float = Field(0.03, ge=0, lt=1)
    weight_decay: float = Field(0.0, ge=0, le=1)
    max_grad_norm: float = Field(1.0, gt=0, le=1e6)
    epochs: float = Field(3, gt=0, le=10000)
    max_steps: int | None = Field(None, ge=1, le=MAX_STEPS)  # overrides epochs when set
    per_device_batch: int = Field(1, ge=1, le=MAX_BATCH)
    # The paper's effective batch (1 per device x 4 GPUs); gradient accumulation makes up the rest,
    # so the same config gives the same optimisation on 1 process or on 4.
    global_batch: int = Field(4, ge=1, le=MAX_GLOBAL_BATCH)
    # qlora: LoRA on the --model checkpoint loaded in 4 bits (bitsandbytes NF4; SFT only, needs CUDA)
    finetune: Literal["full", "lora", "qlora"] = "full"
    lora: LoraConfig = LoraConfig()
    freeze_vision: bool = False
    freeze_projector: bool = False
    # tokens; a longer sample is dropped (never cut), and counted
    max_length: int | None = Field(None, ge=16, le=MAX_TOKENS)
    save_steps: int = Field(500, ge=1, le=MAX_STEPS)
    save_total_limit: int = Field(3, ge=1, le=10000)
    logging_steps: int = Field(10, ge=1, le=MAX_STEPS)
    bf16: Literal["auto", True, False] = "auto"  # auto: on where the hardware has it, off on CPU
    # auto: on for a full fine-tune on CUDA, off on CPU and for LoRA (trainers.gradient_checkpointing)
    gradient_checkpointing: Literal["auto", True, False] = "auto"
    # Loggers of the Trainer (transformers' report_to names: tensorboard, wandb, mlflow, ...); [] = none.
    report_to: list[REPORTERS] = []


class SFTConfig(TrainCommon):
    lambda_weight: float = Field(1.2, ge=0, le=1000)  # λ of L = L_reason + λ (L_traj + L_meta), paper §3.3
    # The TPO reference is "the best SFT checkpoint" (§3.4): by val L2 when a val split exists, else the last.
    select: Literal["val_l2", "last"] = "val_l2"
    # val samples used to rank checkpoints; None = all
    select_max_samples: int | None = Field(None, ge=1, le=MAX_SAMPLES)
    select_subset: Literal["first", "spread"] = "first"  # which select_max_samples (as eval.subset)
    # Opt-in (not the paper's): this many train scenes (a choice seeded by the run's seed) are left out of SFT
    # and are where TPO / GRPO draw their prompts (llavida_core/training/holdout.py). 0 = every scene for both.
    rl_holdout_scenes: int = Field(0, ge=0, le=MAX_SAMPLES)


def _check_from_sft(cfg: TrainCommon, stage: str) -> None:
    """What a stage training on from the SFT model (its reference: TPO, GRPO) refuses."""
    if cfg.finetune == "qlora":
        raise ValueError(f"{stage}.finetune qlora is not supported (the SFT model is the reference); use lora")
    if cfg.freeze_vision is False and cfg.lr_vision == 0:
        raise ValueError(f"{stage}.freeze_vision is false but {stage}.lr_vision is 0")


class TPOConfig(TrainCommon):
    lr_vision: float = Field(0.0, ge=0, le=MAX_LR)
    epochs: float = Field(1, gt=0, le=10000)
    freeze_vision: bool = True
    beta: float = Field(0.1, gt=0, le=100)
    k: int = Field(16, ge=2, le=MAX_GROUP)
    temperature: float = Field(1.5, gt=0, le=100)
    top_p: float = Field(1.0, gt=0, le=1)
    max_new_tokens: int = Field(1024, ge=8, le=MAX_NEW_TOKENS)
    sample_batch: int = Field(1, ge=1, le=MAX_BATCH)  # prompts per generate call (each with k return sequences)
    reward: str = "l2"
    # "worst": an unparseable sample ranks worst and can be y- (issue / paper reading);
    # "skip": unparseable samples never enter a pair (a named variant, not the default).
    unparsed: Literal["worst", "skip"] = "worst"
    # Opt-in pair filter (not the paper's): a prompt whose y- is within this many metres of d of its y+ gives
    # no pair (drop reason "small_gap"); an unparsed y- counts as infinitely far. None = the paper's ranking.
    min_gap_m: float | None = Field(None, ge=0, le=MAX_COORD_M)
    # y- of a pair: "worst" (the paper's: the sample farthest from the GT) or the opt-in "greedy" (the
    # reference's greedy answer, when the best sample beats it by min_gap_m or more: DPO then moves the answer
    # that is evaluated toward a better sample).
    rejected: Literal["worst", "greedy"] = "worst"
    # Opt-in SFT term on y+ (trl's rpo_alpha): loss = DPO + rpo_alpha * mean NLL per token of y+. 0 = the paper.
    rpo_alpha: float = Field(0.0, ge=0, le=1000)
    max_prompts: int | None = Field(None, ge=1, le=MAX_SAMPLES)  # cap on training prompts sampled; None = all
    # Word truncation applied to answers in training (the official code cut at 90); None = none.
    # Each pair is checked that its chosen trajectory survives it.
    max_answer_words: int | None = Field(None, ge=1, le=MAX_TOKENS)

    @model_validator(mode="after")
    def _vision(self):
        _check_from_sft(self, "tpo")
        return self


class GRPOConfig(TrainCommon):
    """Online RL from the selected SFT checkpoint (not in the paper; beside TPO, docs/recipe.md "GRPO").

    Each optimizer step takes ``global_batch`` training prompts, samples ``group_size`` answers per prompt
    from the current policy, scores them with the run's ``rewards``, and takes the clipped policy-gradient
    step on the group-normalised advantages with a KL penalty (β) to the SFT reference."""

    lr_vision: float = Field(0.0, ge=0, le=MAX_LR)
    epochs: float = Field(1, gt=0, le=10000)
    freeze_vision: bool = True
    group_size: int = Field(8, ge=2, le=MAX_GROUP)  # G answers per prompt
    beta: float = Field(0.04, ge=0, le=100)  # KL(π || π_ref) weight (k3 estimator per token); 0 = no reference
    clip_eps: float = Field(0.2, gt=0, lt=1)  # PPO clip of the ratio π / π_old
    # Optimizer steps per sampled batch (μ): 1 = on-policy (the ratio is 1, the clip inactive); more reuse a
    # batch's samples for μ steps, the clip keeping later steps near the sampling policy.
    iterations: int = Field(1, ge=1, le=1000)
    temperature: float = Field(1.0, gt=0, le=100)
    top_p: float = Field(1.0, gt=0, le=1)
    max_new_tokens: int = Field(1024, ge=8, le=MAX_NEW_TOKENS)
    max_prompts: int | None = Field(None, ge=1, le=MAX_SAMPLES)  # cap on the training prompts used; None = all
    # Reward of an answer the rewards cannot score (no trajectory): its group's lowest score minus this
    # (it ranks worst, as in TPO's pairs).
    unparsed_penalty: float = Field(1.0, ge=0, le=1e6)
    # GRPO's group normalisation: advantages = (r - mean) / std (``std``) or r - mean (``none``, Dr. GRPO).
    scale_rewards: Literal["std", "none"] = "std"

    @model_validator(mode="after")
    def _grpo(self):
        _check_from_sft(self, "grpo")
        if self.max_length is not None:
            raise ValueError("grpo.max_length is not used (answers are capped by grpo.max_new_tokens); leave it unset")
        if self.iterations > 1 and self.save_steps % self.iterations:
            raise ValueError(f"grpo.save_steps ({self.save_steps}) must be a multiple of grpo.iterations "
                             f"({self.iterations}): a resume starts a new sampled batch")
        return self


class RewardTerm(_Strict):
    """One term of the composed reward: a registered reward plugin, its weight, its options."""

    name: str
    weight: float = Field(1.0, ge=-1e6, le=1e6)
    options: dict[str, Any] = {}


class EvalConfig(_Strict):
    split: Literal["val", "train"] = "val"
    max_new_tokens: int = Field(1024, ge=8, le=MAX_NEW_TOKENS)
    batch_size: int = Field(8, ge=1, le=MAX_BATCH)
    max_samples: int | None = Field(None, ge=1, le=MAX_SAMPLES)
    # Which max_samples: the first N in record order (scene by scene), or N spread evenly over the split.
    subset: Literal["first", "spread"] = "first"
    baselines: list[str] = ["constant-velocity", "constant-velocity-yaw", "ego-mlp"]
    # Prefill the assistant turn with the direct-output trigger ("### Correct action:").
    direct_prefill: bool = False
    # Perception of the evaluated prompts (training stays on gt): "gt" or e.g. "bevformer:/abs/results_nusc.json";
    # a non-gt value builds an evaluation variant of the val split (RUN/dataset/perception_eval/).
    perception: str = "gt"
    perception_options: dict[str, Any] = {}  # e.g. {"allow_missing": true, "score_threshold": 0.3}


class RunConfig(_Strict):
    schema_version: Literal[1] = SCHEMA_VERSION
    profile: str = "paper"
    backbone: str | None = None
    preset: Literal["test", "tiny"] | None = None
    model: str | None = None
    backbone_options: dict[str, Any] = {}  # the backbone's load options (validated by the backbone)
    seed: int = Field(0, ge=0, le=MAX_SEED)
    data: DataConfig = DataConfig()
    sft: SFTConfig = SFTConfig()
    tpo: TPOConfig = TPOConfig()
    grpo: GRPOConfig = GRPOConfig()
    # The reward TPO ranks its samples by and GRPO maximises: a weighted sum of reward plugins, e.g.
    # [{name: l2, weight: 1.0}, {name: collision, weight: 0.5}, {name: format, weight: 0.1}]. [] = tpo.reward
    # alone (the paper's: rank by d, the L2 at 1/2/3 s).
    rewards: list[RewardTerm] = []
    eval: EvalConfig = EvalConfig()

    @model_validator(mode="after")
    def _source(self):
        if self.preset is not None and self.model is not None:
            raise ValueError("give either preset or model, not both")
        if self.rewards and self.tpo.reward != "l2":
            raise ValueError("give either rewards or tpo.reward, not both")
        return self

    def to_dict(self) -> dict:
        return self.model_dump(mode="json")


# ---------------------------------------------------------------- profiles
# A profile is a partial config merged over the paper's defaults. The paper's values stay the defaults.
PROFILES: dict[str, dict] = {
    "paper": {},
    # The README's main job on 2 CPU cores (<= 10 min with build and eval): the front view, schema_first,
    # direct cm_fixed answers after an ego state ending with the history and velocity in the same fixed-width
    # steps (constant velocity becomes a copy at a fixed distance: what made the tiny model plan), the brief
    # instruction (75 instead of 365 constant tokens), batch 4 x 2000 steps (samples seen decide it on 2
    # cores: docs/benchmarks.md "Recipe"), an lr that lets a random-initialised model learn.
    "demo": {
        "data": {
            # v1.0-trainval: the mini split has only 10 scene names; 10 scenes (272 train samples) overfit.
            # 120 scenes: with 60 the model learned each scene's speeds instead of copying the velocity
            # (seed 1 missed it); only the front camera is drawn (the others are never read).
            "version": "v1.0-trainval",
            "synthetic": {"scenes": 120, "density": 6, "image_size": [112, 63], "render": "front"},
            "options": {"prompt": {"layout": "schema_first", "views": "front", "answer_format": "cm_fixed",
                                   "history_format": "cm_fixed", "instruction": "brief"},
                        "direct_ratio": 1.0, "max_objects": 2},
        },
        "sft": {
            "lr_llm": 2e-3, "lr_vision": 2e-3, "lr_projector": 2e-3, "lr_scheduler": "cosine",
            "warmup_ratio": 0.03, "epochs": 50, "max_steps": 2000, "per_device_batch": 4, "global_batch": 4,
            "save_steps": 1000, "save_total_limit": 2, "logging_steps": 50, "select": "val_l2",
            "select_max_samples": 32, "select_subset": "spread",
        },
        "tpo": {
            # y+ = the best of K = 8 at tau 0.7, y- = the reference's greedy answer when y+ beats it by 0.2 m or
            # more (rejected: greedy, min_gap_m; unparsed samples skipped), the SFT term on y+ (rpo_alpha), a
            # small lr: the paper's pairs (unparsed y-, tau 1.0) and lr 1e-4 made the tiny planner worse or
            # noisier, worst-sample y- moved it both ways (docs/benchmarks.md "Recipe").
            "lr_llm": 3e-5, "lr_projector": 3e-5, "epochs": 3, "per_device_batch": 2, "global_batch": 4,
            "k": 8, "temperature": 0.7, "max_new_tokens": 100, "sample_batch": 8, "max_prompts": 96,
            "unparsed": "skip", "min_gap_m": 0.2, "rpo_alpha": 1.0, "rejected": "greedy", "save_steps": 50,
            "logging_steps": 5,
        },
        # GRPO (opt-in: --stages build,sft,grpo,eval): as TPO's sampling (tau 0.7, caps), 4 prompts x G = 8 answers
        # per step, the lr of TPO (docs/benchmarks.md "GRPO").
        "grpo": {
            "lr_llm": 3e-5, "lr_projector": 3e-5, "epochs": 2, "per_device_batch": 4, "global_batch": 4,
            "group_size": 8, "temperature": 0.7, "max_new_tokens": 100, "max_prompts": 96, "save_steps": 12,
            "logging_steps": 4,
        },
        # 120 val samples spread over every val scene (the first 120 are the first three scenes only).
        "eval": {"max_new_tokens": 100, "batch_size": 16, "direct_prefill": False, "max_samples": 120,
                 "subset": "spread"},
        # What one backbone's tiny preset needs beside the recipe: LLaVA-NeXT writes numbers as LLaMA-3's
        # 3-digit tokens, which the from-scratch model learns to copy more slowly than Qwen's single digits; at
        # lr 2e-3 it only tied constant velocity in 2000 steps, at 4e-3 it beats it on seed 0, not on seed 1
        # (Qwen2.5-VL at 4e-3 does not learn: docs/benchmarks.md "Backbone comparison").
        "backbones": {"llava_next": {"sft": {"lr_llm": 4e-3, "lr_vision": 4e-3, "lr_projector": 4e-3}}},
    },
    # The test suite's end-to-end run (< 2 minutes): two scenes, a handful of steps.
    "test": {
        "data": {
            "synthetic": {"scenes": 2, "density": 3, "image_size": [64, 36]},
            "options": {"prompt": {"layout": "schema_first", "views": "front"}, "direct_ratio": 1.0},
        },
        "sft": {
            "lr_llm": 1e-3, "lr_vision": 1e-3, "lr_projector": 1e-3, "epochs": 1, "max_steps": 4,
            "per_device_batch": 1, "global_batch": 2, "save_steps": 2, "save_total_limit": 2,
            "logging_steps": 1, "select_max_samples": 4,
        },
        "tpo": {
            "lr_llm": 1e-4, "lr_projector": 1e-4, "per_device_batch": 1, "global_batch": 2, "max_steps": 2,
            "k": 2, "temperature": 1.0, "max_new_tokens": 24, "sample_batch": 4, "max_prompts": 4,
            "save_steps": 1, "logging_steps": 1,
        },
        "grpo": {
            "lr_llm": 1e-4, "lr_projector": 1e-4, "per_device_batch": 1, "global_batch": 2, "max_steps": 2,
            "group_size": 2, "temperature": 1.0, "max_new_tokens": 24, "max_prompts": 4, "save_steps": 1,
            "logging_steps": 1,
        },
        "eval": {"max_new_tokens": 24, "batch_size": 8, "max_samples": 8, "baselines": ["constant-velocity"]},
    },
}

PRESET_PROFILES = {"tiny": "demo", "test": "test", None: "paper"}


def deep_merge(base: dict, over: dict) -> dict:
    """``over`` merged into a copy of ``base``; nested dicts merge, anything else replaces."""
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


_NUMBER = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")




def parse_sets(items, flag: str = "--set") -> dict:
    """``["a.b=1", "c=[x, y]"]`` -> ``{"a": {"b": 1}, "c": ["x", "y"]}``: dotted keys, values read as YAML
    (``true``, ``0.5``, ``null``, ``[1, 2]``; anything else is a string)."""
    import yaml

    out: dict = {}
    for item in items or ():
        key, sep, text = item.partition("=")
        parts = key.strip().split(".")
        if not sep or not all(p.strip() for p in parts):
            raise UserError(f"{flag} {item!r}: expected KEY=VALUE with a dotted KEY, e.g. prompt.views=front")
        try:
            value = safe_yaml(text, f"{flag} {brief_repr(item)}", f"{flag} value") if text.strip() else ""
        except yaml.YAMLError:
            value = text
        if isinstance(value, str) and _NUMBER.fullmatch(value.strip()):
            value = float(value)  # YAML 1.1 reads 1e-4 (no dot) as a string
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part.strip(), {})
            if not isinstance(node, dict):
                raise UserError(f"{flag} {item!r}: {part} was already given a value")
        node[parts[-1].strip()] = value
    return out


def _error_line(err: ValidationError, source: str) -> str:
    first = err.errors()[0]
    where = ".".join(str(p) for p in first["loc"]) or "(top level)"
    if first["type"] == "extra_forbidden":
        return f"{source}: unknown config key {where!r}"
    return f"{source}: {where}: {first['msg']}"


def validate(data: dict, source: str = "config") -> RunConfig:
    try:
        return RunConfig.model_validate(data)
    except ValidationError as err:
        raise UserError(_error_line(err, source)) from None


# A config is a few kB (configs/demo.yaml: 3 kB). 10**6 keys (11 MB) took minutes to parse before pydantic
# refused the first one (256 kB parse in about a second); nesting 10**5 deep overflowed the YAML composer's
# recursion (a traceback).
MAX_CONFIG_BYTES = 2**18
MAX_CONFIG_DEPTH = 32


def safe_yaml(text: str, where: str, what: str = "run config"):
    """``yaml.safe_load`` of config text with its limits: no aliases, nesting at most ``MAX_CONFIG_DEPTH``
    (checked on the parser's events, which do not recurse), libyaml's parser when it is installed."""
    import yaml

    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    depth = 0
    for event in yaml.parse(text, Loader=loader):
        # Aliases (*name) are refused: nine nested ones make a 426-byte file expand to gigabytes when the
        # resolved config (or a dataset's metadata) is written out. A config never needs them.
        if isinstance(event, yaml.AliasEvent):
            raise UserError(f"{where}: YAML aliases (*name) are not allowed in a {what}")
        depth += isinstance(event, yaml.CollectionStartEvent) - isinstance(event, yaml.CollectionEndEvent)
        if depth > MAX_CONFIG_DEPTH:
            raise UserError(f"{where}: nested deeper than {MAX_CONFIG_DEPTH} levels (a {what} needs a few)")
    return yaml.load(text, Loader=loader)


def load_yaml(path, what: str = "run config") -> dict:
    """A YAML/JSON mapping from ``path`` (a run config, or ``build-dataset --options``); one-line errors."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise UserError(f"{what} file not found: {path}")
    size = path.stat().st_size
    if size > MAX_CONFIG_BYTES:
        raise UserError(f"{path}: {size} bytes; a {what} is at most {MAX_CONFIG_BYTES} bytes")
    try:
        data = safe_yaml(path.read_text(encoding="utf-8"), str(path), what)
    except UnicodeDecodeError:
        raise UserError(f"{path}: not UTF-8 text") from None
    except yaml.YAMLError as err:
        raise UserError(f"{path}: not valid YAML ({str(err).splitlines()[0]})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise UserError(f"{path}: a {what} must be a mapping, got {type(data).__name__}")
    return data


def dump_yaml(config: RunConfig) -> str:
    import yaml

    return yaml.safe_dump(config.to_dict(), sort_keys=False, default_flow_style=False)


def resolve(*, file: str | Path | None = None, overrides: dict | None = None,
            profile: str | None = None) -> RunConfig:
    """Paper defaults < profile < YAML file < ``overrides`` (CLI flags, ``None`` values ignored)."""
    user = load_yaml(file) if file is not None else {}
    overrides = {k: v for k, v in (overrides or {}).items() if v is not None}
    preset = overrides.get("preset", user.get("preset"))
    if overrides.get("model") is not None:
        preset = None
        user.pop("preset", None)
    name = profile or overrides.get("profile") or user.get("profile") or PRESET_PROFILES.get(preset, "paper")
    if name not in PROFILES:
        raise UserError(f"unknown recipe profile {name!r}; known: {', '.join(sorted(PROFILES))}")
    backbone = overrides.get("backbone") or user.get("backbone") or PROFILES[name].get("backbone")
    merged = deep_merge(_for_backbone(PROFILES[name], backbone, "profile"),
                        _for_backbone(_nested(user), backbone, str(file)))
    merged = deep_merge(merged, _for_backbone(_nested(overrides), backbone, "--set"))
    merged["profile"] = name
    return validate(merged, str(file) if file is not None else "config")


def _for_backbone(layer: dict, backbone: str | None, where: str) -> dict:
    """A layer with its ``backbones: {NAME: {...}}`` entry for the run's backbone merged over the rest (the
    entries of other backbones dropped): what one backbone's preset needs beside a shared recipe."""
    if "backbones" not in layer:
        return layer
    per = layer["backbones"]
    if not isinstance(per, dict) or not all(isinstance(v, dict) for v in per.values()):
        raise UserError(f"{where}: backbones: expected a mapping of backbone name to config values")
    rest = {k: v for k, v in layer.items() if k != "backbones"}
    return deep_merge(rest, per.get(backbone, {}))


def _nested(layer: dict) -> dict:
    """A layer with version 1's flat ``data.options`` prompt keys nested, so that a flat key in a user's file
    overrides the profile's nested one instead of clashing with it."""
    options = (layer.get("data") or {}).get("options") if isinstance(layer.get("data"), dict) else None
    if not isinstance(options, dict):
        return layer
    try:
        nested = nest_v1(options)
    except ValueError as err:
        raise UserError(f"data.options: {err}") from None
    return {**layer, "data": {**layer["data"], "options": nested}}


def read_run_config(path) -> RunConfig:
    return validate(load_yaml(path), str(path))


PROFILE_HEADER = """\
# The demo recipe profile (what `llavida train --preset tiny` uses), as a file to copy and edit.
# tests/test_training_config.py keeps it equal to the built-in profile (llavida_core/config.py);
# regenerate with: python -c "from llavida_core.config import export_profile; print(export_profile('demo'), end='')"
# Sized for 2 CPU cores: 120 synthetic scenes (only the front camera drawn), the front view, schema_first,
# direct cm_fixed answers with the ego history and velocity in the same fixed-width cm steps, the brief
# instruction, at most 2 objects in the prompt, batch 4 x 2000 steps at an lr that lets a randomly initialised
# model learn, TPO on parsed pairs with an SFT term, token caps.
# The paper's values stay the defaults (with --model). Use: llavida train ... --config configs/demo.yaml
"""


def export_profile(name: str) -> str:
    """A profile as YAML (``configs/demo.yaml`` is ``export_profile("demo")``)."""
    import yaml

    return PROFILE_HEADER + yaml.safe_dump({"profile": name, **PROFILES[name]}, sort_keys=False)
