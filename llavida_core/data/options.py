"""The one options schema of a NuScenes-TP build: ``PromptOptions`` inside ``BuildOptions`` inside
``RunConfig.data.options``.

Written with ``model_dump`` into ``DS/metadata.json`` (``options``) and into each saved model's
``llavida_training.json`` (``data_options``), read back with ``model_validate``. What a prediction must
share with training is the prompt (``MATCHED``: the fields of :class:`PromptOptions`), derived here, not
listed again elsewhere.

Version 1 (datasets, checkpoints and run configs written before the nesting) had the prompt options flat
beside the rest, ``variant`` spelled ``prompt_variant``; :func:`nest_v1` reads that form, nothing writes it.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from llavida_core.bounds import MAX_SEED
from llavida_core.data.meta_actions import MetaActionConfig
from llavida_core.data.reasoning import OpenAIOptions
from llavida_core.perception import DEFAULT_KAPPA_S, DEFAULT_L0_M
from llavida_core.prompts import PromptOptions

# Options that change what the model sees; a prediction must use the same ones. (``perception`` is not here:
# the paper trains on GT objects and evaluates on detections. ``direct_ratio`` is a mixing ratio.)
MATCHED = tuple(PromptOptions.model_fields)
_V1_NAME = {"variant": "prompt_variant"}  # a PromptOptions field -> its flat version-1 key
_V1_KEYS = {_V1_NAME.get(k, k): k for k in MATCHED}  # flat version-1 key -> PromptOptions field


def nest_v1(data: dict) -> dict:
    """A version-1 flat options mapping with its prompt keys moved under ``prompt`` (others unchanged).

    A key given both ways (a flat user config merged over a nested profile) is refused: which one wins
    would be a guess."""
    flat = {_V1_KEYS[k]: v for k, v in data.items() if k in _V1_KEYS}
    if not flat:
        return data
    nested = data.get("prompt") or {}
    if not isinstance(nested, dict):
        return data  # the field's own validation names it
    both = sorted(set(flat) & set(nested))
    if both:
        raise ValueError(f"{both[0]} is given flat and under prompt:; give it once, as prompt.{both[0]}")
    out = {k: v for k, v in data.items() if k not in _V1_KEYS}
    out["prompt"] = {**nested, **flat}
    return out


def flatten_v1(data: dict) -> dict:
    """The inverse of :func:`nest_v1`: a version-2 options mapping in version 1's flat spelling."""
    out = {k: v for k, v in data.items() if k != "prompt"}
    out.update({_V1_NAME.get(k, k): v for k, v in (data.get("prompt") or {}).items()})
    return out


class LabelerSpec(BaseModel):
    """``labeler: {name, options}``: a registered meta-action labeler and its options (parsed by the labeler's
    own options class when the build starts; the rule labeler's are ``thresholds``)."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field("rule", min_length=1, max_length=100)
    options: dict[str, Any] = {}


def rule_thresholds(options: dict) -> MetaActionConfig:
    """``labeler.options`` of the rule labeler as its thresholds (a bad one: ValueError naming it)."""
    from pydantic import ValidationError

    try:
        return MetaActionConfig.model_validate(options)
    except ValidationError as err:
        first = err.errors()[0]
        raise ValueError(f"labeler.options.{'.'.join(map(str, first['loc']))}: {first['msg']}") from None


class BuildOptions(BaseModel):
    """Every option of a build; all of it is recorded in DS/metadata.json."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    prompt: PromptOptions = PromptOptions()  # what the model sees (must match at prediction)
    direct_ratio: float = Field(0.0, ge=0.0, le=1.0)  # share of direct-output samples
    seed: int = Field(0, ge=0, le=MAX_SEED)  # of the per-sample direct choice
    perception: str = "gt"
    perception_options: dict[str, Any] = {}  # passed to the provider's configure(), e.g. score_threshold
    l0: float = Field(DEFAULT_L0_M, ge=0, le=1000)  # m
    kappa: float = Field(DEFAULT_KAPPA_S, ge=0, le=100)  # s
    max_objects: int | None = Field(None, ge=0, le=1000)  # None: all within L(v)
    all_categories: bool = False  # objects of every category, not only the ten detection classes
    thresholds: MetaActionConfig = MetaActionConfig()  # the rule labeler's options
    labeler: LabelerSpec = LabelerSpec()  # the meta-action labeler (kind ``labeler``)
    mission_threshold_m: float = Field(2.0, ge=0, le=1000)
    annotator: Literal["template", "openai"] = "template"
    openai: OpenAIOptions = OpenAIOptions()
    on_rejected: Literal["drop", "direct", "keep"] = "drop"
    drop_incomplete_train: bool = True  # train keeps only keyframes with the full 3 s future
    check_images: bool = True

    @model_validator(mode="before")
    @classmethod
    def _version_1(cls, data):
        return nest_v1(data) if isinstance(data, dict) else data

    @model_validator(mode="after")
    def _rule_thresholds(self):
        """One spelling of the rule labeler's options: ``labeler: {name: rule, options: {...}}`` is stored as
        ``thresholds`` (so both spellings make the same dataset, fingerprint and metadata)."""
        if self.labeler.name == "rule" and self.labeler.options:
            if self.thresholds != MetaActionConfig():
                raise ValueError("the rule labeler's thresholds are given twice (thresholds and labeler.options); "
                                 "give them once")
            self.thresholds = rule_thresholds(self.labeler.options)
            self.labeler = LabelerSpec()
        elif self.labeler.name != "rule" and self.thresholds != MetaActionConfig():
            raise ValueError(f"thresholds are the rule labeler's options; labeler {self.labeler.name!r} does not "
                             f"read them (drop them or choose labeler rule)")
        return self

    def labeler_options(self) -> dict:
        """The options the chosen labeler is configured with: ``thresholds`` for the rule labeler."""
        return self.thresholds.model_dump() if self.labeler.name == "rule" else dict(self.labeler.options)


def prompt_of(data_options: dict) -> PromptOptions:
    """The prompt options recorded in a ``data_options`` / ``options`` mapping (either version)."""
    nested = nest_v1(dict(data_options))
    return PromptOptions.model_validate(nested.get("prompt", {}))


def mismatch(trained: PromptOptions, used: PromptOptions) -> tuple[str, Any, Any] | None:
    """The first prompt field that differs: ``(name, trained value, used value)``, or None."""
    a, b = trained.model_dump(mode="json"), used.model_dump(mode="json")
    for key in MATCHED:
        if a[key] != b[key]:
            return key, a[key], b[key]
    return None
