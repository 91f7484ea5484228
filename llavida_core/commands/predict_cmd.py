"""``llavida predict``: greedy answers of a model on a dataset split (JSONL that ``llavida evaluate`` reads)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from llavida_core.bounds import MAX_SAMPLES, MAX_SEED, check_range
from llavida_core.errors import UserError

SUBSETS = ("first", "spread")  # --subset, as the config's eval.subset


def resolve_device(device: str):
    import torch

    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device not in ("cpu", "cuda") and not device.startswith("cuda:"):
        raise UserError(f"--device must be auto, cpu or cuda[:N], not {device!r}")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"--device {device}: no CUDA device is available")
    return torch.device(device)


def load_backbone(registry, backbone: str | None, preset: str | None, model: str | None, *, seed: int = 0,
                  dtype: str = "float32", device: str = "auto"):
    """``(loaded, model_dir or None)`` from ``--preset`` (built in code) or ``--model`` (a directory or hub id);
    ``--dtype`` is the backbone option ``dtype``, parsed through the registry as ``llavida train`` parses
    ``backbone_options`` (the same bad option, the same line)."""
    import torch

    from llavida_core.console import quiet_libraries
    from llavida_core.modelio.saved import backbone_of

    if (preset is None) == (model is None):
        raise UserError("give exactly one of --preset or --model")
    backbone = backbone_of(model, backbone)  # a model llavida saved names its backbone
    if not backbone:
        why = "with --preset" if preset is not None else "(the model has no llavida_training.json naming it)"
        raise UserError(f"--backbone is required {why}; see `llavida plugins list`")
    check_range(seed, "--seed", 0, MAX_SEED)
    spec = registry.backbone(backbone)
    options = registry.backbone_options(spec, {"dtype": dtype})
    dev = resolve_device(device)
    with quiet_libraries():  # no "Loading weights" bar
        if preset is not None:
            loaded, model_dir = spec.preset(preset, seed=seed, options=options), None
        else:
            loaded, model_dir = spec.load(model, options), (Path(model) if Path(model).is_dir() else None)
    loaded.model.to(device=dev, dtype=getattr(torch, options.dtype))
    loaded.model.eval()
    return loaded, model_dir


def _check_paths(dataset: Path | None, output: Path | None, model: str | None, tokens) -> None:
    """--dataset and --output given, the output none of the inputs (before anything is loaded)."""
    from llavida_core.paths import check_output_file, dataset_inputs

    if dataset is None:
        raise UserError("--dataset is required")
    if output is None:
        raise UserError("--output is required")
    token_files = [t[1:] for t in tokens or () if t.startswith("@")]
    check_output_file(output, inputs=[*dataset_inputs(dataset), model if model and Path(model).is_dir() else None,
                                      *token_files])


def _checked_dataset(dataset: Path, limit: int | None, subset: str):
    """The dataset, once --limit and --subset are checked."""
    from llavida_core.data.dataset import load_dataset

    if limit is not None:
        check_range(limit, "--limit", 1, MAX_SAMPLES)
    if subset not in SUBSETS:
        raise UserError(f"--subset must be one of {', '.join(SUBSETS)}, not {subset!r}")
    if not (dataset / "metadata.json").is_file():
        raise UserError(f"dataset not found: {dataset / 'metadata.json'}")
    return load_dataset(dataset)


def _summarize(rows: list[dict], output: Path, options, trained, preset) -> None:
    """One JSON line on stderr (samples, parsed, mode), then the parse warning if the answers call for one."""
    from llavida_core.inference.predict import parse_warning

    parsed = sum(r["trajectory"] is not None for r in rows)
    print(json.dumps({"output": str(output), "samples": len(rows), "parsed": parsed, "mode": options.mode,
                      "kv_cache": options.kv_cache}), file=sys.stderr)
    warning = parse_warning(rows, options.mode, options.new_tokens, trained, preset)
    if warning:
        print(warning, file=sys.stderr)


def predict_command(
    ctx: typer.Context,
    backbone: Annotated[str | None, typer.Option("--backbone", help="Backbone plugin name (default: the one "
                                                 "the --model's llavida_training.json names).")] = None,
    preset: Annotated[str | None, typer.Option("--preset", help="An untrained preset built in code: test | tiny.")] = None,
    model: Annotated[str | None, typer.Option("--model", help="A trained model directory (or hub id).")] = None,
    dataset: Annotated[Path | None, typer.Option("--dataset", help="A NuScenes-TP dataset directory.")] = None,
    split: Annotated[str, typer.Option("--split", help="train | val.")] = "val",
    tokens: Annotated[list[str] | None, typer.Option("--tokens", help="Only these sample tokens (comma-separated, "
                                              "repeatable, or @FILE with one per line).")] = None,
    mode: Annotated[str | None, typer.Option("--mode", help="What the answer is prefilled with: full (nothing; "
                                             "the model may reason first) | direct ('### Correct action:', "
                                             "canonical answers) | compact ('### traj-cm:', compact and cm_fixed "
                                             "answers). Default: the --model's own, from its answer format "
                                             "(llavida_training.json); else full.")] = None,
    limit: Annotated[int | None, typer.Option("--limit", help="Only N samples of the split (after --tokens): "
                                              "see --subset.")] = None,
    subset: Annotated[str, typer.Option("--subset", help="Which --limit N: first (record order) | spread (evenly "
                                        "over the split, as the eval stage's eval.subset).")] = "first",
    kv_cache: Annotated[bool, typer.Option("--kv-cache/--no-kv-cache", help="Reuse the KV cache of the constant "
                                           "prompt prefix (text before the first image).")] = True,
    batch_size: Annotated[int, typer.Option("--batch-size", help="Samples per forward; >1 divides batch times "
                                            "evenly among its samples.")] = 1,
    max_new_tokens: Annotated[int | None, typer.Option("--max-new-tokens", help="Default: 2048 full, 256 direct, "
                                                "128 compact.")] = None,
    output: Annotated[Path | None, typer.Option("--output", help="answers.jsonl to write.")] = None,
    device: Annotated[str, typer.Option("--device", help="auto | cpu | cuda[:N].")] = "auto",
    dtype: Annotated[str, typer.Option("--dtype", help="float32 | bfloat16 | float16 | float64.")] = "float32",
    seed: Annotated[int, typer.Option("--seed", help="Weight-init seed of a --preset model.")] = 0,
    timings: Annotated[bool, typer.Option("--timings/--no-timings", help="Write prefill/roll-out times "
                                          "(--no-timings writes null: byte-identical reruns).")] = True,
):
    """Greedy answers on a dataset split -> JSONL {token, text, trajectory, meta_actions, prefill_ms,
    rollout_ms, output_tokens}, which `llavida evaluate --predictions` reads."""
    from llavida_core.cli import get_registry
    from llavida_core.inference.predict import (
        PredictOptions,
        check_model_options,
        parse_tokens,
        predict,
        resolve_mode,
        select_samples,
        trained_with,
    )
    from llavida_core.io import write_jsonl
    from llavida_core.modelio.samples import pick

    _check_paths(dataset, output, model, tokens)
    trained = trained_with(model) if preset is None else None
    mode = resolve_mode(mode, trained)  # before the data and the model are loaded
    options = PredictOptions(mode=mode, kv_cache=kv_cache, batch_size=batch_size, max_new_tokens=max_new_tokens,
                             timings=timings)
    options.check()
    ds = _checked_dataset(dataset, limit, subset)
    samples = pick(select_samples(ds, split, parse_tokens(tokens)), limit, subset)
    if model is not None and Path(model).is_dir():
        check_model_options(model, ds)  # before the (slow) model load
    loaded, _ = load_backbone(get_registry(ctx), backbone, preset, model, seed=seed, dtype=dtype, device=device)
    rows = predict(loaded, samples, options)
    write_jsonl(output, rows)
    _summarize(rows, output, options, trained, preset)


def register(app: typer.Typer) -> None:
    app.command("predict")(predict_command)
