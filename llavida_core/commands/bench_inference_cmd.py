"""``llavida bench latency | sampling | answer-tokens`` (paper §4.4 / Table 5, issue 7)."""

from __future__ import annotations

import platform
from pathlib import Path
from typing import Annotated

import typer

from llavida_core.bounds import MAX_GROUP, MAX_NEW_TOKENS, MAX_REPEATS, MAX_SAMPLES, MAX_SCENES, check_range
from llavida_core.errors import UserError


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UserError(f"--image-size must look like 1600x900, not {text!r}") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise UserError(f"--image-size must be within 16..4096 per side, got {text}")
    return w, h


def environment(loaded=None) -> dict:
    import torch
    import transformers

    env = {"torch": torch.__version__, "transformers": transformers.__version__, "python": platform.python_version(),
           "machine": platform.machine(), "cpu_threads": torch.get_num_threads()}
    if loaded is not None:
        p = next(loaded.model.parameters())
        env["device"] = str(p.device)
        env["dtype"] = str(p.dtype).replace("torch.", "")
        env["parameters"] = sum(x.numel() for x in loaded.model.parameters())
        if p.device.type == "cuda":
            env["gpu"] = torch.cuda.get_device_name(p.device)
    return env


def _emit(result: dict, as_json: bool, output: Path | None) -> None:
    from llavida_core.io import dumps, write_json

    if output is not None:
        write_json(output, result)
    if as_json or output is None:
        print(dumps(result, indent=2 if not as_json else None))


def _check_output(output: Path | None, *inputs) -> None:
    """``--output`` is a writable file path and none of the inputs, before the (slow) benchmark."""
    from llavida_core.paths import check_output_file

    if output is not None:
        check_output_file(output, inputs=inputs)


def _check_scenes(scenes: int) -> None:
    """``--scenes`` of the synthetic prompt set, before the (slow) model load (the mini split's own limit,
    10, is checked when the set is made: it needs the devkit's split lists, seconds to import)."""
    check_range(scenes, "--scenes", 1, MAX_SCENES)


def _model(ctx, backbone, preset, model, device, dtype, seed):
    from llavida_core.cli import get_registry
    from llavida_core.commands.predict_cmd import load_backbone

    return load_backbone(get_registry(ctx), backbone, preset, model, seed=seed, dtype=dtype, device=device)[0]


BackboneOpt = Annotated[str, typer.Option("--backbone", help="Backbone plugin name.")]
PresetOpt = Annotated[str, typer.Option("--preset", help="test | tiny (untrained, built in code).")]
ModelOpt = Annotated[str, typer.Option("--model", help="A model directory instead of a preset.")]
DeviceOpt = Annotated[str, typer.Option("--device", help="auto | cpu | cuda[:N].")]
DtypeOpt = Annotated[str, typer.Option("--dtype", help="float32 | bfloat16 | float16 | float64.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="One line of JSON on stdout.")]
OutputOpt = Annotated[Path, typer.Option("--output", help="Also write the JSON here.")]
SizeOpt = Annotated[str, typer.Option("--image-size", help="Camera images are resized to WxH (nuScenes: 1600x900).")]
ScenesOpt = Annotated[int, typer.Option("--scenes", help="Synthetic scenes to build the prompts from.")]


def latency_command(ctx: typer.Context, backbone: BackboneOpt = None, preset: PresetOpt = None,
                    model: ModelOpt = None,
                    samples: Annotated[int, typer.Option("--samples", help="Prompts per mode.")] = 2,
                    repeats: Annotated[int, typer.Option("--repeats", help="Timed runs per prompt.")] = 2,
                    image_size: SizeOpt = "1600x900", device: DeviceOpt = "auto", dtype: DtypeOpt = "float32",
                    seed: int = 0, scenes: ScenesOpt = 2, as_json: JsonOpt = False, output: OutputOpt = None):
    """Table 5: prefill / roll-out / total ms for full -> direct -> front only -> KV cache (-> compact)."""
    from llavida_core.inference.bench import latency, synthetic_dataset

    check_range(samples, "--samples", 1, MAX_SAMPLES)  # more than the dataset has: all of it
    check_range(repeats, "--repeats", 1, MAX_REPEATS)
    _check_scenes(scenes)
    size = _size(image_size)
    _check_output(output, model)
    loaded = _model(ctx, backbone, preset, model, device, dtype, seed)
    with synthetic_dataset(scenes=scenes, seed=seed) as ds:
        result = latency(loaded, ds, samples=samples, repeats=repeats, image_size=size)
    result.update(backbone=loaded.spec.name, preset=preset, model=model, environment=environment(loaded))
    _emit(result, as_json, output)


def sampling_command(ctx: typer.Context, backbone: BackboneOpt = None, preset: PresetOpt = None,
                     model: ModelOpt = None,
                     k: Annotated[int, typer.Option("--k", help="Samples per prompt (TPO's K).")] = 16,
                     new_tokens: Annotated[int, typer.Option("--new-tokens", help="Tokens sampled per row "
                                                             "(forced).")] = 32,
                     repeats: Annotated[int, typer.Option("--repeats", help="Timed runs of each.")] = 2,
                     image_size: SizeOpt = "1600x900", device: DeviceOpt = "auto", dtype: DtypeOpt = "float32",
                     seed: int = 0, scenes: ScenesOpt = 2, as_json: JsonOpt = False, output: OutputOpt = None):
    """TPO sampling: generate(num_return_sequences=K) vs one prefill expanded K ways (six-view full prompt)."""
    from llavida_core.inference.bench import sampling, synthetic_dataset

    check_range(k, "--k", 1, MAX_GROUP)
    check_range(new_tokens, "--new-tokens", 1, MAX_NEW_TOKENS)
    check_range(repeats, "--repeats", 1, MAX_REPEATS)
    _check_scenes(scenes)
    size = _size(image_size)
    _check_output(output, model)
    loaded = _model(ctx, backbone, preset, model, device, dtype, seed)
    with synthetic_dataset(scenes=scenes, seed=seed) as ds:
        result = sampling(loaded, ds, k=k, new_tokens=new_tokens, repeats=repeats, image_size=size, seed=seed)
    result.update(backbone=loaded.spec.name, preset=preset, model=model, environment=environment(loaded))
    _emit(result, as_json, output)


def answer_tokens_command(
        dataset: Annotated[Path | None, typer.Option("--dataset", help="Count this dataset's gold answers "
                                              "(default: a synthetic set built in a temp dir).")] = None,
        scenes: ScenesOpt = 2, seed: int = 0, as_json: JsonOpt = False, output: OutputOpt = None):
    """Tokens of the full, direct and compact answer forms with LLaMA-3's and Qwen's vocabularies."""
    from llavida_core.inference.bench import answer_tokens, dataset_records, synthetic_dataset
    from llavida_core.paths import dataset_inputs

    _check_output(output, *dataset_inputs(dataset))
    if dataset is None:
        _check_scenes(scenes)
    if dataset is not None:
        from llavida_core.data.dataset import load_dataset

        if not (dataset / "metadata.json").is_file():
            raise UserError(f"dataset not found: {dataset / 'metadata.json'}")
        result = answer_tokens(dataset_records(load_dataset(dataset)))
    else:
        with synthetic_dataset(scenes=scenes, seed=seed) as ds:
            result = answer_tokens(dataset_records(ds))
    result["dataset"] = str(dataset) if dataset else f"synthetic ({scenes} scenes, seed {seed})"
    _emit(result, as_json, output)
