"""Resolving a model source (local directory or hub id) without retry loops, and meta-device inspection."""

from __future__ import annotations

import json
import os
from importlib import resources
from pathlib import Path

from llavida_core.errors import UserError
from llavida_core.io import read_json


def _offline() -> bool:
    return any(os.environ.get(v, "") not in ("", "0", "false", "False")
               for v in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE"))


def resolve_source(source: str) -> tuple[str, dict]:
    """``(path_or_id, from_pretrained kwargs)`` for a local directory or a hub id.

    A local-looking path that does not exist fails at once; a hub id is only tried against the local
    HF cache when offline (``HF_HUB_OFFLINE``), so the caller gets one clear error instead of retries.
    """
    source = str(source)
    path = Path(source).expanduser()
    if path.is_dir():
        if not (path / "config.json").is_file():
            raise UserError(f"{path}: not a model directory (no config.json)")
        return str(path), {"local_files_only": True}
    if path.exists():
        raise UserError(f"{path}: expected a model directory, found a file")
    hub_id = source.count("/") == 1 and not source.startswith((".", "/", "~")) and " " not in source
    if not hub_id:
        raise UserError(f"model directory not found: {source}")
    if _offline() or _in_hf_cache(source):
        return source, {"local_files_only": True}
    host = _hub_host()
    if not _reachable(*host):
        # huggingface_hub would retry each file for ~25 s; say it once instead.
        raise UserError(f"could not load {source!r}: not a local directory, not in the Hugging Face cache, "
                        f"and the hub ({host[0]}) is unreachable; pass a local directory")
    return source, {"local_files_only": False}


def _in_hf_cache(repo_id: str) -> bool:
    try:
        from huggingface_hub import try_to_load_from_cache

        return isinstance(try_to_load_from_cache(repo_id, "config.json"), str)
    except (OSError, ValueError):  # an unreadable cache or a malformed id is the same as no cache
        return False


def _hub_host() -> tuple[str, int]:
    from urllib.parse import urlparse

    url = urlparse(os.environ.get("HF_ENDPOINT") or "https://huggingface.co")
    return url.hostname or "huggingface.co", url.port or (80 if url.scheme == "http" else 443)


def _reachable(host: str, port: int, timeout: float = 3.0) -> bool:
    import socket

    try:
        socket.create_connection((host, port), timeout=timeout).close()
        return True
    except OSError:
        return False


def hub_error(source: str, err: Exception) -> UserError:
    """One line for a hub id that could not be loaded (offline, missing, or gated)."""
    why = "offline (HF_HUB_OFFLINE set) and not in the local cache" if _offline() else type(err).__name__
    return UserError(f"could not load {source!r} from the Hugging Face hub: {why}; "
                     f"pass a local directory instead")


def vendored_config(package: str, filename: str) -> dict:
    """A real-size ``config.json`` shipped inside a plugin package."""
    return json.loads(resources.files(package).joinpath(filename).read_text(encoding="utf-8"))


def build_on_meta(config_dict: dict, model_class=None):
    """Build the architecture of ``config_dict`` on the meta device (no memory, no weights)."""
    import torch
    from transformers import AutoConfig, AutoModelForImageTextToText

    cfg = AutoConfig.for_model(**config_dict)
    with torch.device("meta"):
        if model_class is None:
            return AutoModelForImageTextToText.from_config(cfg)
        return model_class(cfg)


def count_parameters(model) -> int:
    """Exact parameter count; tied weights are one tensor and count once."""
    seen, total = set(), 0
    for p in model.parameters():  # parameters() already yields each shared tensor once
        if id(p) not in seen:
            seen.add(id(p))
            total += p.numel()
    return total


WEIGHT_FILES = ("model.safetensors.index.json", "model.safetensors", "pytorch_model.bin.index.json",
                "pytorch_model.bin")
TOKENIZER_FILES = ("tokenizer.json", "tokenizer.model", "tokenizer_config.json", "vocab.json")
PROCESSOR_FILES = ("processor_config.json", "preprocessor_config.json")


def check_model_files(path: Path) -> None:
    """A local model directory has readable weights, a tokenizer and a processor (UserError naming the file).

    Cheap: safetensors files are checked by their header and length, not read; what ``from_pretrained``
    would only find after the build stage (hours on trainval) fails here in milliseconds.
    """
    path = Path(path)
    found = next((name for name in WEIGHT_FILES if (path / name).is_file()), None)
    if found is None:
        raise UserError(f"{path}: no model weights (expected one of {', '.join(WEIGHT_FILES)})")
    if found.endswith(".index.json"):
        index = read_json(path / found, "weight index")
        weight_map = index.get("weight_map") if isinstance(index, dict) else None
        if not isinstance(weight_map, dict) or not weight_map:
            raise UserError(f"{path / found}: no weight_map")
        shards = sorted(set(map(str, weight_map.values())))
        for shard in shards:
            shard_path = (path / shard).resolve()
            if shard_path.parent != path.resolve():
                raise UserError(f"{path / found}: shard {shard!r} is outside the model directory")
            if not shard_path.is_file():
                raise UserError(f"{path / found}: shard {shard} is missing")
            if shard.endswith(".safetensors"):
                check_safetensors(shard_path)
    elif found.endswith(".safetensors"):
        check_safetensors(path / found)
    if not any((path / name).is_file() for name in TOKENIZER_FILES):
        raise UserError(f"{path}: no tokenizer (expected one of {', '.join(TOKENIZER_FILES)})")
    if not any((path / name).is_file() for name in PROCESSOR_FILES):
        raise UserError(f"{path}: no processor (expected one of {', '.join(PROCESSOR_FILES)})")


def check_safetensors(path: Path) -> None:
    """The file is a whole safetensors file: its header parses and its length is what the header says."""
    import struct

    size = path.stat().st_size
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            n = struct.unpack("<Q", head)[0] if len(head) == 8 else -1
            if not 0 < n <= min(size - 8, 100 * 2**20):
                raise ValueError("bad header length")
            header = json.loads(f.read(n))
        ends = [int(t["data_offsets"][1]) for k, t in header.items() if k != "__metadata__"]
    except (OSError, ValueError, TypeError, KeyError, IndexError, AttributeError):
        raise UserError(f"{path}: not a readable safetensors file (corrupt or truncated)") from None
    if 8 + n + max(ends, default=0) != size:
        raise UserError(f"{path}: truncated or corrupt safetensors file ({size} bytes, the header describes "
                        f"{8 + n + max(ends, default=0)})")


def checkpoint_dtype(source: str) -> str | None:
    """The dtype a local checkpoint's ``config.json`` declares (``dtype``, or the legacy ``torch_dtype``)."""
    config = Path(source).expanduser() / "config.json"
    if not config.is_file():
        return None
    data = read_json(config, "model config")
    dtype = (data.get("dtype") or data.get("torch_dtype")) if isinstance(data, dict) else None
    return dtype if isinstance(dtype, str) else None
