"""Generic transformers-based backbone: what a plugin subclasses (see docs/writing-a-backbone-plugin.md).

A plugin provides the model-specific pieces as small methods:

- ``model_class()``             the transformers model class (import inside),
- ``build_tokenizer(preset)``   a locally trained tokenizer with the real special tokens,
- ``build_processor(tokenizer, preset, options)``  the real processor class around it,
- ``preset_config(tokenizer, preset)``  a small config dict of the real architecture,
- ``processor_kwargs(options)`` per-call processor settings the tiler maps to (resolution controls),
- ``vision_tokens(config, image_hw, options)``  vision tokens one camera image yields,
- class attributes ``name``, ``checkpoint``, ``template``, ``module_keys``, ``config_file``,
  ``chat_template`` (a :class:`~llavida_core.template.ChatTemplate`), ``image_token``.

Everything else (loading, presets, inspection, encoding with spans, collation, save) is shared here.
"""

from __future__ import annotations

import abc
from pathlib import Path
from typing import Any, ClassVar

from llavida_core.backbone import FLOAT_DTYPES, PRESETS, Backbone, BackboneOptions, Encoded, LoadedBackbone
from llavida_core.backbones import encoding
from llavida_core.backbones.loading import (
    build_on_meta,
    check_loading_info,
    check_model_files,
    check_weight_coverage,
    checkpoint_dtype,
    count_parameters,
    held_logs,
    hub_error,
    resolve_source,
    vendored_config,
)
from llavida_core.backbones.pooling import resolve_tiler
from llavida_core.errors import UserError
from llavida_core.io import read_json, write_json
from llavida_core.prompts import CAMERA_ORDER
from llavida_core.template import ChatTemplate

NUSCENES_IMAGE_HW = (900, 1600)  # nuScenes camera images, height x width


class HFLoadedBackbone(LoadedBackbone):
    """A transformers model + processor, encoding with :func:`encoding.encode_conversation`."""

    def __init__(self, spec: HFBackbone, model, processor, options: BackboneOptions):
        self.spec = spec
        self.model = model
        self.processor = processor
        self.options = options

    @property
    def pad_token_id(self) -> int:
        tok = self.tokenizer
        return tok.pad_token_id if tok.pad_token_id is not None else tok.eos_token_id

    def processor_kwargs(self) -> dict:
        return self.spec.processor_kwargs(self.options)

    def encode(self, messages: list[dict], images: list, answer: str | None = None) -> Encoded:
        return encoding.encode_conversation(self.processor, messages, images, answer, image_token=self.image_token,
                                            processor_kwargs=self.processor_kwargs())

    def collate(self, items: list[Encoded], *, padding_side: str = "right") -> dict[str, Any]:
        return encoding.collate(items, pad_token_id=self.pad_token_id, padding_side=padding_side)

    def save(self, directory, *, dtype: str | None = None) -> None:
        """``save_pretrained`` of model and processor; ``dtype`` casts the saved weights (the model is not
        touched), then the backbone makes the files loadable by plain transformers (:meth:`HFBackbone.after_save`)."""
        import torch

        state_dict = None
        if dtype is not None:
            if dtype not in FLOAT_DTYPES:  # int8 / bool casts destroyed every weight
                raise UserError(f"backbone {self.spec.name} option save_dtype: {dtype!r} is not one of "
                                f"{', '.join(FLOAT_DTYPES)}")
            target = getattr(torch, dtype)
            state_dict = {k: v.to(target) if v.is_floating_point() else v for k, v in self.model.state_dict().items()}
        self.model.save_pretrained(directory, state_dict=state_dict)
        if dtype is not None:  # save_pretrained writes the model's own dtype; say what the weights are
            config = read_json(Path(directory) / "config.json", "model config")
            for part in [config] + [v for v in config.values() if isinstance(v, dict) and "dtype" in v]:
                part["dtype"] = dtype
            write_json(Path(directory) / "config.json", config)
        self.processor.save_pretrained(directory)
        self.spec.after_save(Path(directory))


class HFBackbone(Backbone):
    """Shared behaviour of the transformers backbones. Subclasses fill in the model-specific parts."""

    config_file: ClassVar[str]  # vendored real-size config.json, inside the plugin package
    config_package: ClassVar[str]  # the plugin package holding it
    chat_template: ClassVar[ChatTemplate]
    image_token: ClassVar[str]  # the placeholder the chat template writes per image
    loaded_class: ClassVar[type[HFLoadedBackbone]] = HFLoadedBackbone
    preset_sizes: ClassVar[dict[str, dict]] = {}
    # For benchmarks of real-size models without their tokenizer files (bench/gpu_latency.py): the real
    # vocabulary's family (``llama3`` / ``qwen``), and whether the forward reads ``mm_token_type_ids``.
    vocabulary: ClassVar[str] = "qwen"
    token_type_ids: ClassVar[bool] = False

    # ------------------------------------------------------------ model-specific parts
    @abc.abstractmethod
    def model_class(self):
        """The transformers model class."""

    @abc.abstractmethod
    def build_tokenizer(self, preset: str):
        """A locally trained tokenizer carrying the real special tokens and chat template."""

    @abc.abstractmethod
    def build_processor(self, tokenizer, preset: str, options: BackboneOptions):
        """The real processor class around ``tokenizer``."""

    @abc.abstractmethod
    def preset_config(self, tokenizer, preset: str) -> dict:
        """Keyword arguments of the model's config class for a small preset."""

    @abc.abstractmethod
    def vision_tokens(self, config: dict, image_hw: tuple[int, int], options: BackboneOptions) -> dict:
        """``{"vision_tokens": int, "placeholder_tokens": int}`` for one image of ``image_hw`` under the
        real config: features fed to the LM, and the tokens its placeholder expands into (with wrappers)."""

    def processor_kwargs(self, options: BackboneOptions) -> dict:
        """Per-call processor settings (resolution controls the tiler maps to)."""
        return {}

    def prepare_processor(self, processor, options: BackboneOptions):
        """Apply load options to a loaded processor (e.g. resolution budgets). Returns it."""
        return processor

    def real_image_inputs(self, config: dict, images: list, options: BackboneOptions) -> tuple[dict, list[int],
                                                                                             tuple[str, str]]:
        """For a real-size model without its processor files (latency benchmarks): the model kwargs of
        ``images`` through the image processor the options configure, the vision tokens of each image, and
        the text the processor writes before and after each image's tokens."""
        raise NotImplementedError(f"backbone {self.name} has no real_image_inputs")

    def after_save(self, directory: Path) -> None:
        """Rewrite saved files so plain transformers loads them (a custom model type back to the stock one)."""

    # ------------------------------------------------------------ shared
    def template_for(self, options: BackboneOptions) -> ChatTemplate:
        """The options' chat template (a registered one, looked up by ``Registry.backbone_options``), or the
        backbone's own; it must write the backbone's image placeholder."""
        chosen = options.template
        if chosen is None or chosen == self.chat_template.name:
            return self.chat_template
        if isinstance(chosen, str):
            raise UserError(f"backbone {self.name} option template: {chosen!r} is a name; templates other than "
                            f"{self.chat_template.name!r} are looked up through the plugin registry "
                            f"(Registry.backbone_options)")
        if chosen.image_placeholder != self.chat_template.image_placeholder:
            raise UserError(f"backbone {self.name} option template: {chosen.name!r} writes images as "
                            f"{chosen.image_placeholder!r}, the backbone's processor expands "
                            f"{self.chat_template.image_placeholder!r}")
        return chosen

    @staticmethod
    def _set_template(processor, template: ChatTemplate) -> None:
        processor.chat_template = template.jinja
        tokenizer = getattr(processor, "tokenizer", None)
        if tokenizer is not None:
            tokenizer.chat_template = template.jinja

    def real_config(self) -> dict:
        return vendored_config(self.config_package, self.config_file)


    def load(self, source: str, options: BackboneOptions | dict | None = None, *,
             quantization: str | None = None) -> HFLoadedBackbone:
        """``quantization="nf4"``: the weights in 4 bits (bitsandbytes, for QLoRA; needs CUDA)."""
        options = self.parse_options(options)
        resolve_tiler(options.tiler)
        template = self.template_for(options)  # a bad choice fails before anything loads
        path, kwargs = resolve_source(source)  # before the heavy imports: a bad path fails in milliseconds

        import torch

        self.check_model_type(path)
        if Path(path).is_dir():
            check_model_files(Path(path))
            checkpoint_dtype(path)
        dtype = getattr(torch, options.dtype, None)
        if not isinstance(dtype, torch.dtype):
            raise UserError(f"backbone {self.name} option dtype: unknown torch dtype {options.dtype!r}")
        if quantization == "nf4":
            from transformers import BitsAndBytesConfig

            kwargs["quantization_config"] = BitsAndBytesConfig(
                load_in_4bit=True, bnb_4bit_quant_type="nf4", bnb_4bit_use_double_quant=True,
                bnb_4bit_compute_dtype=torch.bfloat16)
        elif quantization is not None:
            raise UserError(f"backbone {self.name}: unknown quantization {quantization!r} (known: nf4)")
        model, processor = self._from_pretrained(source, path, dtype, options, kwargs)
        model.eval()
        processor = self.prepare_processor(processor, options)
        if options.template is not None:  # chosen explicitly: over the checkpoint's own
            self._set_template(processor, template)
        from llavida_core.chat_render import check_processor_template

        check_processor_template(processor, source)
        return self.loaded_class(self, model, processor, options)

    def _from_pretrained(self, source: str, path: str, dtype, options: BackboneOptions, kwargs: dict):
        """Model and processor through transformers. Whatever their files break is one line (they come from
        elsewhere: a tokenizer.json that is not one raised a KeyError), and so are tensors the weights lack or
        hold in another shape: transformers would leave them random and go on."""
        from transformers import AutoProcessor

        try:
            with held_logs("transformers.modeling_utils"):  # its load report, when we refuse what it reports
                # mismatched shapes reported by name (a 4-bit load keeps transformers' own error: packed shapes)
                model, info = self.model_class().from_pretrained(
                    path, dtype=dtype, trust_remote_code=options.trust_remote_code, output_loading_info=True,
                    ignore_mismatched_sizes="quantization_config" not in kwargs, **kwargs)
                check_loading_info(source, info)
            processor = AutoProcessor.from_pretrained(path, trust_remote_code=options.trust_remote_code, **kwargs)
        except UserError:
            raise
        except Exception as err:
            if isinstance(err, OSError) and kwargs.get("local_files_only") and not Path(path).is_dir():
                raise hub_error(source, err) from None
            lines = str(err).strip().splitlines() or [""]
            why = lines[0] if isinstance(err, (OSError, ValueError)) and lines[0] else \
                f"{type(err).__name__}: {lines[0][:200]}"
            raise UserError(f"could not load {source}: {why}") from None
        return model, processor

    def model_types(self) -> set[str]:
        """``model_type`` values of checkpoints this backbone loads: the real one and its model class's."""
        return {self.real_config()["model_type"], self.model_class().config_class.model_type}

    def check_source(self, source: str) -> str:
        """Check a model source before any stage runs (UserError, one line); returns it, absolute if local.

        A local directory must be a checkpoint of this backbone with readable weights, a tokenizer and a
        processor; a hub id must be cached or the hub reachable (:func:`resolve_source`).
        """
        path, _ = resolve_source(source)
        if not Path(path).is_dir():
            return path
        self.check_model_type(path)
        check_model_files(Path(path))
        checkpoint_dtype(path)
        check_weight_coverage(Path(path), self.model_class())
        return str(Path(path).resolve())

    def check_model_type(self, path: str) -> None:
        config = Path(path) / "config.json"
        if not config.is_file():
            return  # a hub id: transformers reads it
        data = read_json(config, "model config")
        model_type = data.get("model_type") if isinstance(data, dict) else None
        if model_type not in self.model_types():
            raise UserError(f"{config}: model_type {model_type!r} is not a checkpoint of backbone {self.name} "
                            f"(expected {' or '.join(sorted(map(repr, self.model_types())))})")

    def preset(self, name: str, *, seed: int = 0, options: BackboneOptions | dict | None = None) -> HFLoadedBackbone:
        import torch

        if name not in PRESETS:
            raise UserError(f"unknown preset {name!r} for backbone {self.name}; known: {', '.join(PRESETS)}")
        options = self.parse_options(options)
        resolve_tiler(options.tiler)
        template = self.template_for(options)
        tokenizer = self.build_tokenizer(name)
        tokenizer.chat_template = template.jinja
        processor = self.build_processor(tokenizer, name, options)
        self._set_template(processor, template)
        config_cls = self.model_class().config_class
        config = config_cls(**self.preset_config(tokenizer, name))
        # Seed only the weight init, restoring the caller's RNG afterwards.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = self.model_class()(config)
        model.eval()
        model.config.name_or_path = f"llavida-preset:{self.name}/{name}"
        return self.loaded_class(self, model, processor, options)

    def inspect(self) -> dict:
        config = self.real_config()
        model = build_on_meta(config, self.model_class())
        options = self.options()
        counts = self.vision_tokens(config, NUSCENES_IMAGE_HW, options)
        text_tokens, method = self.prompt_text_tokens()
        return {
            "name": self.name,
            "checkpoint": self.checkpoint,
            "model_class": type(model).__name__,
            "parameters": count_parameters(model),
            "tiler": options.tiler,
            "image_hw": list(NUSCENES_IMAGE_HW),
            "vision_tokens_per_image": int(counts["vision_tokens"]),
            "placeholder_tokens_per_image": int(counts["placeholder_tokens"]),
            "prompt_text_tokens": text_tokens,
            "prompt_text_tokens_method": method,
            "prompt_tokens_six_views": text_tokens + 6 * int(counts["placeholder_tokens"]),
        }

    def prompt_text_tokens(self) -> tuple[int, str]:
        """Text tokens of the appendix-B prompt with six image placeholders, rendered by the chat template.

        Counted with the ``tiny`` preset's locally trained tokenizer (the real vocabularies are not shipped),
        minus the six placeholders themselves: an over-estimate, since a 128k-150k vocabulary merges more.
        """
        from llavida_core.backbones.tokenizer import APPENDIX_B_PROMPT

        tokenizer = self.build_tokenizer("tiny")
        text = APPENDIX_B_PROMPT.format(
            ego="speed 5.43 m/s, acceleration 0.12 m/s^2, yaw rate 0.01 rad/s, history [(0.00, -8.10), "
                "(0.00, -6.08), (0.01, -4.05), (0.00, -2.03)], mission goal FORWARD",
            perception="car at (3.52, 12.40) moving (0.00, 4.10) m/s, pedestrian at (-6.20, 8.75) moving "
                       "(0.80, 0.00) m/s")
        content = [{"type": "image"} for _ in CAMERA_ORDER] + [{"type": "text", "text": text}]
        rendered = self.chat_template.render([{"role": "user", "content": content}], add_generation_prompt=True)
        n = len(tokenizer(rendered, add_special_tokens=False)["input_ids"]) - rendered.count(self.image_token)
        return n, ("appendix-B prompt with an example ego state and two objects, six image placeholders, "
                   "rendered with the chat template, tokenised by the tiny preset's local tokenizer "
                   "(placeholders excluded; an over-estimate of the real vocabulary's count)")
