"""Saved models: a stage's model (the backbone's own save format plus ``llavida_training.json``) and the
Trainer's ``checkpoint-N`` folders beside it.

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
    (``data_options``: the dataset's :class:`~llavida_core.data.options.BuildOptions`) and the sha256 of every
    file beside it. ``directory`` is the stage's own: what a save cut short by a kill left there is removed."""
    from llavida_core.paths import remove_own_tree

    directory = Path(directory)
    remove_own_tree(directory, "stage model folder")  # never through a symlink planted there
    directory.mkdir(parents=True)
    model = loaded.model
    if hasattr(model, "merge_and_unload"):  # a LoRA model: save merged full weights (loadable as is)
        model = model.merge_and_unload()
        loaded.model = model
    loaded.save(directory, dtype=dtype)
    write_json(directory / TRAINING_FILE, {"backbone": backbone, "stage": stage,
                                           "data_options": data_options.model_dump(mode="json"),
                                           **(extra or {}),
                                           "weights_sha256": weight_digests(directory),
                                           "files_sha256": file_digests(directory)})


def _sha256(path: Path) -> str:
    import hashlib

    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _is_weights(path: Path) -> bool:
    return path.suffix in (".safetensors", ".bin")


def weight_digests(directory) -> dict[str, str]:
    """sha256 of each weight file (``*.safetensors``, ``*.bin``) of a saved model, by file name."""
    return {p.name: _sha256(p) for p in sorted(Path(directory).iterdir()) if _is_weights(p) and p.is_file()}


def file_digests(directory) -> dict[str, str]:
    """sha256 of every other file of a saved model (config, generation config, tokenizer, processor, chat
    templates), by path relative to it; the training record itself is left out."""
    root = Path(directory)
    return {p.relative_to(root).as_posix(): _sha256(p) for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != TRAINING_FILE and not (p.parent == root and _is_weights(p))}


def check_digests(model_dir) -> None:
    """The files of a model a stage saved are the ones it saved: a changed, zeroed, swapped, missing or added
    file is refused by name (they loaded silently). A training record without ``weights_sha256`` is refused
    too; one from before ``files_sha256`` has its weights checked."""
    info = training_options(model_dir)
    if info is None:
        return  # not saved by llavida (e.g. a hub checkpoint): nothing to compare
    where = Path(model_dir) / TRAINING_FILE
    if not info.get("weights_sha256"):
        raise UserError(f"{where}: no weights_sha256: the weights cannot be checked; rerun the stage that saved "
                        f"this model")
    _compare(model_dir, info["weights_sha256"], weight_digests(model_dir))
    if "files_sha256" in info:
        _compare(model_dir, info["files_sha256"], file_digests(model_dir))


def _compare(model_dir, recorded: dict, now: dict) -> None:
    for name in sorted(set(recorded) | set(now)):
        path = Path(model_dir) / name
        if name not in now:
            raise UserError(f"{path}: recorded in {TRAINING_FILE} when the model was saved, but missing")
        if name not in recorded:
            raise UserError(f"{path}: not among the files recorded in {TRAINING_FILE} (added after the save)")
        if now[name] != recorded[name]:
            raise UserError(f"{path}: does not match the sha256 recorded when it was saved ({TRAINING_FILE}): "
                            f"the file was changed or damaged; rerun the stage")


def training_options(model_dir) -> dict | None:
    """The model's training record (None when it has none), its fields checked: a record that is not an
    object, or digests that are not ``{name: sha256}``, are one line, not a crash."""
    path = Path(model_dir) / TRAINING_FILE
    if not path.is_file():
        return None
    info = read_json(path, "training record")
    if not isinstance(info, dict):
        raise UserError(f"{path}: expected a JSON object, found {type(info).__name__}")
    if not isinstance(info.get("data_options", {}), dict):
        raise UserError(f"{path}: data_options is not an object")
    for key in ("weights_sha256", "files_sha256"):
        digests = info.get(key, {})
        if not isinstance(digests, dict) or not all(
                isinstance(k, str) and isinstance(v, str) and re.fullmatch(r"[0-9a-f]{64}", v)
                for k, v in digests.items()):
            raise UserError(f"{path}: {key} is not a mapping of file names to sha256 digests")
    return info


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
    """``checkpoint-N`` folders, by step (the one scan: SFT's candidates and the resume point)."""
    trainer_dir = Path(trainer_dir)
    if not trainer_dir.is_dir():
        return []
    found = [p for p in trainer_dir.iterdir() if p.is_dir() and re.fullmatch(r"checkpoint-\d+", p.name)]
    return sorted(found, key=lambda p: (checkpoint_step(p), p))


def checkpoint_step(path) -> int:
    return int(Path(path).name.split("-")[1])


def checkpoint_problem(path) -> str | None:
    """Why a ``checkpoint-N`` directory cannot be resumed from (a kill mid-save), or None when it is whole.

    transformers' ``get_last_checkpoint`` only looks at the name, so a checkpoint cut short by a kill was
    picked on every rerun and failed every time (``trainer_state.json`` missing or truncated).
    """
    import json

    path = Path(path)
    try:
        state = json.loads((path / "trainer_state.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return "no readable trainer_state.json"
    if not isinstance(state, dict) or state.get("global_step") != int(path.name.rsplit("-", 1)[-1]):
        return "trainer_state.json does not match its step"
    weights = ("model.safetensors", "model.safetensors.index.json", "adapter_model.safetensors",
               "pytorch_model.bin")
    if not any((path / w).is_file() for w in weights):
        return "no model weights"
    for name in ("optimizer.pt", "scheduler.pt"):
        if not (path / name).is_file():
            return f"no {name}"
    return None


def last_checkpoint(output_dir) -> str | None:
    """The newest complete ``checkpoint-N`` in ``output_dir``; incomplete ones are skipped with a note."""
    import sys

    for path in reversed(checkpoint_dirs(output_dir)):
        problem = checkpoint_problem(path)
        if problem is None:
            return str(path)
        print(f"note: skipping incomplete checkpoint {path} ({problem}); resuming from an earlier one",
              file=sys.stderr)
    return None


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


def backbone_of(model, given: str | None) -> str | None:
    """The backbone to load ``model`` (a directory or hub id) with: the one its training record names (as
    transformers' ``Auto*`` classes read ``config.json``), ``given`` when it has no record; a ``given`` that
    differs from the record is one line, not a load of the weights into another family."""
    if model is None or not Path(model).is_dir():
        return given
    info = training_options(model)
    recorded = (info or {}).get("backbone")
    if recorded is None:
        return given
    if not isinstance(recorded, str):
        raise UserError(f"{Path(model) / TRAINING_FILE}: backbone is not a name")
    if given is not None and given != recorded:
        raise UserError(f"{Path(model) / TRAINING_FILE}: the model was trained as backbone {recorded!r}, not "
                        f"--backbone {given!r}; leave --backbone out to use the model's own")
    return recorded
