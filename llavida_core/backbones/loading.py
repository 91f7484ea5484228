"""Resolving a model source (local directory or hub id) without retry loops, and meta-device inspection."""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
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


# Files transformers reads as JSON from a model directory: each must be a JSON object (a broken
# generation_config.json was ignored silently, a list in tokenizer_config.json crashed the load).
JSON_FILES = ("config.json", "generation_config.json", "tokenizer_config.json", "tokenizer.json",
              "special_tokens_map.json", "added_tokens.json", "processor_config.json", "preprocessor_config.json",
              "video_preprocessor_config.json", "chat_template.json", "model.safetensors.index.json")
MAX_HEADER_BYTES = 100 * 2**20


def check_model_files(path: Path) -> None:
    """A local model directory has readable weights, a tokenizer, a processor, JSON files that parse and chat
    templates that compile (UserError naming the file).

    Cheap: safetensors files are checked by their header and length, not read; what ``from_pretrained``
    would only find after the build stage (hours on trainval) fails here in well under a second.
    """
    path = Path(path)
    for name in JSON_FILES:
        if (path / name).is_file():
            json_object(path / name)
    found = next((name for name in WEIGHT_FILES if (path / name).is_file()), None)
    if found is None:
        raise UserError(f"{path}: no model weights (expected one of {', '.join(WEIGHT_FILES)})")
    weight_files(path)
    if not any((path / name).is_file() for name in TOKENIZER_FILES):
        raise UserError(f"{path}: no tokenizer (expected one of {', '.join(TOKENIZER_FILES)})")
    if not any((path / name).is_file() for name in PROCESSOR_FILES):
        raise UserError(f"{path}: no processor (expected one of {', '.join(PROCESSOR_FILES)})")
    check_chat_templates(path)


def json_object(path: Path) -> dict:
    """A JSON file of a model directory as a dict (UserError naming it: not JSON, nested too deeply, not an
    object). Duplicate keys and NaN are tolerated here: these files come from elsewhere."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise UserError(f"{path}: not UTF-8 text") from None
    except json.JSONDecodeError as err:
        raise UserError(f"{path}: not valid JSON ({err.msg} at line {err.lineno}, column {err.colno})") from None
    except RecursionError:
        raise UserError(f"{path}: not valid JSON (nested too deeply)") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: expected a JSON object, found {type(data).__name__}")
    return data


def model_root(path: Path) -> Path:
    """Where a model directory's shards may resolve: the directory itself, or for a Hugging Face cache snapshot
    (``models--org--name/snapshots/<hash>/``, whose files are symlinks into ``../../blobs/``) the cache's folder
    of that model."""
    real = Path(path).resolve()
    if real.parent.name == "snapshots" and real.parent.parent.name.startswith("models--"):
        return real.parent.parent
    return real


def weight_files(path: Path) -> dict[Path, dict]:
    """The safetensors weight files of a model directory with their headers (``{}`` for ``.bin`` weights),
    each checked whole; shards of an index must be plain names that resolve inside :func:`model_root`."""
    path = Path(path)
    found = next(name for name in WEIGHT_FILES if (path / name).is_file())
    if not found.endswith(".index.json"):
        return {path / found: check_safetensors(path / found) if found.endswith(".safetensors") else {}}
    weight_map = json_object(path / found).get("weight_map")
    if not isinstance(weight_map, dict) or not weight_map:
        raise UserError(f"{path / found}: no weight_map")
    root, out = model_root(path), {}
    for shard in sorted(set(map(str, weight_map.values()))):
        shard_path = path / shard
        if Path(shard).name != shard or shard in (".", "..") or \
                (shard_path.exists() and not shard_path.resolve().is_relative_to(root)):
            raise UserError(f"{path / found}: shard {shard!r} is outside the model directory")
        if not shard_path.is_file():
            raise UserError(f"{path / found}: shard {shard} is missing")
        out[shard_path] = check_safetensors(shard_path) if shard.endswith(".safetensors") else {}
    return out


def check_safetensors(path: Path) -> dict:
    """The file is a whole safetensors file: its header parses and its length is what the header says.
    Returns the header's tensors (``name -> {"dtype", "shape", "data_offsets"}``)."""
    import struct

    size = path.stat().st_size
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            n = struct.unpack("<Q", head)[0] if len(head) == 8 else -1
            if not 0 < n <= min(size - 8, MAX_HEADER_BYTES):
                raise ValueError("bad header length")
            header = json.loads(f.read(n))
        tensors = {k: t for k, t in header.items() if k != "__metadata__"}
        ends = [int(t["data_offsets"][1]) for t in tensors.values()]
        for t in tensors.values():
            if not all(isinstance(d, int) and d >= 0 for d in t["shape"]):
                raise ValueError("bad shape")
    except (OSError, ValueError, TypeError, KeyError, IndexError, AttributeError, RecursionError):
        raise UserError(f"{path}: not a readable safetensors file (corrupt or truncated)") from None
    if 8 + n + max(ends, default=0) != size:
        raise UserError(f"{path}: truncated or corrupt safetensors file ({size} bytes, the header describes "
                        f"{8 + n + max(ends, default=0)})")
    return tensors


def check_chat_templates(path: Path) -> None:
    """Every chat template a model directory carries compiles in llavida's budgeted sandbox
    (:mod:`llavida_core.chat_render`)."""
    from llavida_core.chat_render import compile_template, template_error

    found: list[tuple[Path, object]] = []
    for name in ("tokenizer_config.json", "processor_config.json", "chat_template.json"):
        if (path / name).is_file():
            found.append((path / name, json_object(path / name).get("chat_template")))
    jinja = [path / "chat_template.jinja", *sorted((path / "additional_chat_templates").glob("*.jinja"))]
    for file in jinja:
        if file.is_file():
            try:
                found.append((file, file.read_text(encoding="utf-8")))
            except UnicodeDecodeError:
                raise UserError(f"{file}: not UTF-8 text") from None
    for file, template in found:
        texts = [t.get("template") if isinstance(t, dict) else t for t in template] \
            if isinstance(template, list) else [template]
        for text in texts:
            if text is None:
                continue
            if not isinstance(text, str):
                raise UserError(f"{file}: chat_template is a {type(text).__name__}, not a template")
            try:
                compile_template(text)
            except Exception as err:  # a template from elsewhere: whatever fails is one line
                raise UserError(f"{file}: chat template does not compile ({template_error(err)})") from None


def checkpoint_dtype(source: str) -> str | None:
    """The dtype a local checkpoint's ``config.json`` declares (``dtype``, or the legacy ``torch_dtype``); one
    that is not a float dtype is refused (``save_dtype: auto`` would cast every saved weight to it)."""
    from llavida_core.backbone import FLOAT_DTYPES

    config = Path(source).expanduser() / "config.json"
    if not config.is_file():
        return None
    data = read_json(config, "model config")
    dtype = (data.get("dtype") or data.get("torch_dtype")) if isinstance(data, dict) else None
    if dtype is None:
        return None
    if dtype not in FLOAT_DTYPES:
        raise UserError(f"{config}: dtype {dtype!r} is not a float dtype ({', '.join(FLOAT_DTYPES)}); saving "
                        f"in it would destroy the weights")
    return dtype


def check_weight_coverage(path: Path, model_class) -> None:
    """The weights hold at least as many values as the config's architecture has parameters (UserError).

    A checkpoint with none or only some of its tensors loaded with the rest random, and ran (exit 0). Checked
    before any stage from the safetensors headers and the architecture built on the meta device (which also
    refuses a config the model class cannot build); the load itself names the missing tensors.
    """
    import math

    import torch

    path = Path(path)
    data = json_object(path / "config.json")
    files = weight_files(path)
    if "quantization_config" in data or any(p.suffix == ".bin" for p in files):
        return  # packed weights hold fewer values; .bin headers cannot be read without unpickling
    held = sum(math.prod(t["shape"]) for header in files.values() for t in header.values())
    _check_depths(path / "config.json", data, sum(len(header) for header in files.values()))
    try:
        with torch.device("meta"):
            model = model_class(model_class.config_class.from_dict(data))
    except Exception as err:  # the config comes from elsewhere: whatever it breaks is one line
        lines = str(err).strip().splitlines() or [""]
        raise UserError(f"{path / 'config.json'}: not a valid {model_class.__name__} config "
                        f"({type(err).__name__}: {lines[0][:200]})") from None
    needed = count_parameters(model)
    if held < needed:
        raise UserError(f"{path}: the weight files hold {held:,} values but the architecture of config.json has "
                        f"{needed:,} parameters: tensors are missing (they would be random)")


def check_loading_info(source: str, info: dict) -> None:
    """``from_pretrained(..., output_loading_info=True)``'s report: a tensor the weights lack, or hold in another
    shape than the config gives it, is refused by name (transformers initialises it randomly and goes on)."""
    missing = sorted(map(str, info.get("missing_keys") or ()))
    mismatched = sorted(str(m[0]) if isinstance(m, (tuple, list)) else str(m)
                        for m in info.get("mismatched_keys") or ())
    for names, what in ((missing, "are not in the weights"),
                        (mismatched, "have another shape in the weights than config.json gives them")):
        if names:
            more = f" and {len(names) - 3} more" if len(names) > 3 else ""
            raise UserError(f"could not load {source}: {len(names)} of the model's tensors {what} "
                            f"({', '.join(names[:3])}{more}); they would be random")


@contextmanager
def held_logs(name: str):
    """Hold the log records of logger ``name`` while the block runs; pass them on when it succeeds, drop them when
    it raises (transformers' multi-line load report of missing tensors, when llavida refuses them in one line)."""
    import logging

    class Hold(logging.Filter):
        records: list = []

        def filter(self, record):
            self.records.append(record)
            return False

    logger, hold = logging.getLogger(name), Hold()
    hold.records = []
    logger.addFilter(hold)
    try:
        yield
    finally:
        logger.removeFilter(hold)
    for record in hold.records:  # reached only when the block did not raise
        logger.handle(record)


_DEPTH_KEYS = ("num_hidden_layers", "num_layers", "depth", "n_layer")


def _check_depths(where: Path, config: dict, tensors: int) -> None:
    """Every layer holds a tensor: a config asking for more layers than the weights hold tensors is refused
    before the architecture is built (a million layers took minutes and gigabytes on the meta device too)."""
    parts = [config] + [v for v in config.values() if isinstance(v, dict)]
    for part in parts:
        for key in _DEPTH_KEYS:
            value = part.get(key)
            if isinstance(value, int) and value > tensors:
                raise UserError(f"{where}: {key} {value} but the weight files hold {tensors} tensors: tensors are "
                                f"missing, or the config is not this checkpoint's")
