"""Saved models of a run: the backbone's own save format plus ``llavida_training.json``.

``llavida_training.json`` records the data options a model was trained with (layout, views, ablations,
prompt variant), so a later prediction with other options is an error instead of silent garbage.
"""

from __future__ import annotations

import re
from pathlib import Path

from llavida_core.errors import UserError
from llavida_core.io import read_json, write_json

TRAINING_FILE = "llavida_training.json"


def save_model(loaded, directory, *, backbone: str, data_options, stage: str, extra: dict | None = None,
               dtype: str | None = None):
    """Save a stage's model (``dtype``: cast the saved weights, None: as they are) with its training record
    (``data_options``: the dataset's :class:`~llavida_core.data.options.BuildOptions`)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    model = loaded.model
    if hasattr(model, "merge_and_unload"):  # a LoRA model: save merged full weights (loadable as is)
        model = model.merge_and_unload()
        loaded.model = model
    loaded.save(directory, dtype=dtype)
    write_json(directory / TRAINING_FILE, {"backbone": backbone, "stage": stage,
                                           "data_options": data_options.model_dump(mode="json"),
                                           **(extra or {}),
                                           "weights_sha256": weight_digests(directory)})


def weight_digests(directory) -> dict[str, str]:
    """sha256 of each weight file (``*.safetensors``, ``*.bin``) of a saved model, by file name."""
    import hashlib

    out = {}
    for path in sorted(Path(directory).iterdir()):
        if path.suffix in (".safetensors", ".bin") and path.is_file():
            with open(path, "rb") as f:
                out[path.name] = hashlib.file_digest(f, "sha256").hexdigest()
    return out


def check_digests(model_dir) -> None:
    """The weight files are the ones the stage saved (zeroed or swapped same-size files loaded silently)."""
    info = training_options(model_dir)
    recorded = (info or {}).get("weights_sha256")
    if not recorded:
        return  # not saved by llavida, or by a version before the digests
    now = weight_digests(model_dir)
    for name, digest in recorded.items():
        if now.get(name) != digest:
            raise UserError(f"{Path(model_dir) / name}: does not match the sha256 recorded when it was saved "
                            f"({TRAINING_FILE}): the file was changed or damaged; rerun the stage")


def training_options(model_dir) -> dict | None:
    path = Path(model_dir) / TRAINING_FILE
    return read_json(path) if path.is_file() else None


def check_options(model_dir, data_options) -> None:
    """Raise a UserError when the model was trained with other prompt options than the dataset's
    ``data_options`` (:class:`~llavida_core.data.options.BuildOptions`; the fields of ``MATCHED``)."""
    from llavida_core.data.options import mismatch, prompt_of

    info = training_options(model_dir)
    if info is None:
        return  # not trained by llavida (e.g. a hub checkpoint): nothing to compare
    where = Path(model_dir) / TRAINING_FILE
    try:
        trained = prompt_of(info.get("data_options") or {})
    except ValueError as err:  # pydantic's ValidationError too
        raise UserError(f"{where}: data_options are not valid prompt options ({str(err).splitlines()[0]})") from None
    differs = mismatch(trained, data_options.prompt)
    if differs:
        key, theirs, ours = differs
        raise UserError(f"{where}: model trained with prompt.{key}={theirs!r} but the data uses prompt.{key}={ours!r}")


def checkpoint_dirs(trainer_dir) -> list[Path]:
    """``checkpoint-N`` folders, by step."""
    trainer_dir = Path(trainer_dir)
    if not trainer_dir.is_dir():
        return []
    found = [p for p in trainer_dir.iterdir() if p.is_dir() and re.fullmatch(r"checkpoint-\d+", p.name)]
    return sorted(found, key=lambda p: int(p.name.split("-")[1]))


def checkpoint_step(path) -> int:
    return int(Path(path).name.split("-")[1])


def load_checkpoint(backbone, checkpoint, *, base_dir, lora: bool, options=None):
    """A Trainer checkpoint as a loaded backbone: full weights (processor saved beside them), or LoRA
    adapters applied to the base model and merged."""
    checkpoint = Path(checkpoint)
    if not lora:
        return backbone.load(str(checkpoint), options)
    from peft import PeftModel

    loaded = backbone.load(str(base_dir), options)
    loaded.model = PeftModel.from_pretrained(loaded.model, str(checkpoint)).merge_and_unload()
    loaded.model.eval()
    return loaded


def require_model_dir(path) -> Path:
    path = Path(path)
    if not path.is_dir():
        raise UserError(f"model path not found: {path}")
    return path
