"""Resolving a model source (local directory or hub id) without retry loops, and meta-device inspection."""

from __future__ import annotations

import json
import os
from importlib import resources
from pathlib import Path

from llavida_core.errors import UserError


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
