"""The backbone interface: what a VLM adapter plugin provides.

A ``Backbone`` is a cheap spec object (registered at import time); heavy imports happen in its methods.
Loading returns a :class:`LoadedBackbone`, which owns the model + processor and encodes samples.

Messages use one generic format everywhere in llavida::

    [{"role": "system"|"user"|"assistant", "content": [{"type": "text", "text": "..."}, {"type": "image"}, ...]}]

Images are passed separately, in the order of the ``{"type": "image"}`` entries.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Annotated, Any, ClassVar

from pydantic import BaseModel, ConfigDict, WithJsonSchema, field_validator

from llavida_core.template import ChatTemplate
from llavida_core.tiler import Tiler

PRESETS = ("test", "tiny")
# Weights are loaded and saved in a float dtype only: `int8` / `bool` casts destroyed every weight (an all-zero
# lm_head) and the run went on.
FLOAT_DTYPES = ("float32", "bfloat16", "float16", "float64")


class BackboneOptions(BaseModel):
    """Per-backbone load options; plugins subclass it. Listed by ``llavida plugins list --json``."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)
    dtype: str = "float32"
    save_dtype: str = "auto"  # dtype of saved models; auto: the --model checkpoint's own (presets: as trained)
    trust_remote_code: bool = False  # never on by default (security)
    # A registered tiler's name (Registry.backbone_options looks it up, a third party's too), or the Tiler.
    tiler: str | Tiler = "anyres_2x2_pool2"
    # A registered chat template's name (looked up as the tiler is), or the template; None: the backbone's own.
    # It must write the same image placeholder as the backbone's (the processor expands that one).
    template: Annotated[str | ChatTemplate | None, WithJsonSchema({"type": ["string", "null"]})] = None

    @field_validator("dtype", "save_dtype")
    @classmethod
    def _float_dtype(cls, value: str, info):
        allowed = FLOAT_DTYPES + (("auto",) if info.field_name == "save_dtype" else ())
        if value not in allowed:
            raise ValueError(f"{value!r} is not one of {', '.join(allowed)}")
        return value


@dataclass(frozen=True)
class ModuleKeys:
    """Parameter-name prefixes (as in ``model.named_parameters()``) of the three parts of a VLM."""

    vision: tuple[str, ...]
    projector: tuple[str, ...]
    language: tuple[str, ...]
    lora_target: str = r".*language_model.*\.(q_proj|v_proj)"

    def part_of(self, param_name: str) -> str | None:
        """The part a parameter belongs to; the longest matching prefix wins (a projector may sit
        inside the vision tower's namespace, as Qwen2.5-VL's ``model.visual.merger.``)."""
        best, best_len = None, -1
        for part in ("vision", "projector", "language"):
            for prefix in getattr(self, part):
                if param_name.startswith(prefix) and len(prefix) > best_len:
                    best, best_len = part, len(prefix)
        return best


@dataclass
class Encoded:
    """One encoded sample: model inputs (batch dim 1) plus per-token span ids.

    ``span_ids`` uses :data:`llavida_core.answer.SPAN_*`: 0 for prompt and image tokens. ``labels`` is the
    input ids with prompt positions set to -100 (present only when an answer was encoded).
    """

    inputs: dict[str, Any]
    span_ids: Any = None
    labels: Any = None
    prompt_length: int = 0
    meta: dict[str, Any] = field(default_factory=dict)


class Positions:
    """1-D position ids (``cumsum(mask) - 1``) for the prefix-cached decoder (:mod:`llavida_core.modelio.engine`):
    the default of :meth:`LoadedBackbone.positions`. A family with another scheme returns its own object with
    ``prompt`` and ``step`` (Qwen2.5-VL: :class:`llavida_core.backbones.positions.RopeIndexPositions`)."""

    def prompt(self, full_ids, full_mask, batch: dict):
        """``(positions, delta)`` for whole rows; positions (B, L) (or (3, B, L) in a subclass), delta (B, 1)."""
        import torch

        pos = (full_mask.long().cumsum(-1) - 1).clamp(min=0)
        return pos, torch.zeros(full_ids.shape[0], 1, dtype=torch.long, device=full_ids.device)

    @staticmethod
    def step(text_index, delta):
        """Positions (B, 1) of one new token per row: its text index plus the rope delta."""
        return (text_index.reshape(-1, 1) + delta).long()


class LoadedBackbone(abc.ABC):
    """A model + processor pair built or loaded by a :class:`Backbone`."""

    spec: Backbone
    model: Any
    processor: Any
    options: BackboneOptions | None = None  # the load options it was built with

    @property
    def tokenizer(self):
        return getattr(self.processor, "tokenizer", self.processor)

    @property
    def image_token(self) -> str | None:
        """The placeholder the chat template writes per image (the backbone's)."""
        return self.spec.image_token

    def processor_kwargs(self) -> dict:
        """Keyword arguments the processor is called with (pixel budgets); none by default."""
        return {}

    def positions(self):
        """Position ids for the prefix-cached decoder (``prompt(ids, mask, batch) -> (positions, delta)``,
        ``step(text_index, delta)``): by default 1-D (:class:`Positions`); a family with another scheme overrides
        this (Qwen2.5-VL: ``llavida_core.backbones.positions.RopeIndexPositions``)."""
        return Positions()

    @abc.abstractmethod
    def encode(self, messages: list[dict], images: list, answer: str | None = None) -> Encoded:
        """Encode a conversation. With ``answer``, the assistant turn is appended and labelled
        (span ids aligned through image-token expansion); without it, the prompt ends with the
        generation prompt, ready for ``generate``."""

    @abc.abstractmethod
    def collate(self, items: list[Encoded], *, padding_side: str = "right") -> dict[str, Any]:
        """Pad encoded samples into one batch (``labels``/``span_ids`` included when present)."""

    def save(self, directory, *, dtype: str | None = None) -> None:
        """Write model and processor to ``directory``; ``dtype`` (e.g. ``"bfloat16"``) casts the saved weights."""
        if dtype is not None:
            from llavida_core.errors import UserError

            raise UserError(f"backbone {self.spec.name} cannot save in another dtype (save_dtype {dtype!r})")
        self.model.save_pretrained(directory)
        self.processor.save_pretrained(directory)


class Backbone(abc.ABC):
    """A backbone plugin: one small module per model family."""

    name: ClassVar[str]
    checkpoint: ClassVar[str]  # the paper's checkpoint (hub id)
    template: ClassVar[str]  # name of its registered chat template
    options: ClassVar[type[BackboneOptions]] = BackboneOptions
    module_keys: ClassVar[ModuleKeys]
    image_token: ClassVar[str | None] = None  # the placeholder the chat template writes per image

    def parse_options(self, options: BackboneOptions | dict | None) -> BackboneOptions:
        """The load options from a config dict (``backbone_options``), validated by :attr:`options`
        (UserError naming the option)."""
        if options is None:
            return self.options()
        if isinstance(options, dict):
            from llavida_core.plugin_options import validate_options

            return validate_options(self.options, options, f"backbone {self.name}")  # the other kinds' wording
        return options

    @abc.abstractmethod
    def real_config(self) -> dict:
        """The real-size architecture config (vendored JSON, no weights)."""

    @abc.abstractmethod
    def inspect(self) -> dict:
        """Build the real architecture on the meta device; report parameters and token counts."""

    def check_source(self, source: str) -> str:
        """Check a model source before any stage runs (UserError, one line); returns it as it should be stored
        (an absolute path for a local directory). The default accepts any source."""
        return source

    @abc.abstractmethod
    def load(self, source: str, options: BackboneOptions | None = None, *,
             quantization: str | None = None) -> LoadedBackbone:
        """Load model + processor from a local directory or hub id (offline-safe, one clear error);
        ``quantization="nf4"`` loads the weights in 4 bits (QLoRA)."""

    @abc.abstractmethod
    def preset(self, name: str, *, seed: int = 0, options: BackboneOptions | None = None) -> LoadedBackbone:
        """Build a preset (``test`` ~0.3 M parameters, ``tiny`` a few M) in code, tokenizer included."""
