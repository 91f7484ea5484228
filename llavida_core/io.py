"""Atomic file writes (a crash never leaves a half-written output) and small readers with clear errors."""

from __future__ import annotations

import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path

from llavida_core.errors import UserError

_UMASK = os.umask(0)
os.umask(_UMASK)


class DuplicateKeyError(ValueError):
    pass


def _unique_keys(pairs):
    """``object_pairs_hook`` refusing a key written twice (json keeps the last one silently)."""
    out = {}
    for key, value in pairs:
        if key in out:
            raise DuplicateKeyError(f"key {key!r} appears twice in one object")
        out[key] = value
    return out


def _reject_constant(name: str):
    raise DuplicateKeyError(f"{name} is not a JSON number")


def loads(text: str):
    """``json.loads`` that refuses duplicate keys and NaN / Infinity (not JSON; python writes them)."""
    return json.loads(text, object_pairs_hook=_unique_keys, parse_constant=_reject_constant)


@contextmanager
def atomic_open(path, mode: str = "w", **kwargs):
    """Write to a temporary file beside ``path`` and rename it into place on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; outputs get the usual permissions
    try:
        with open(tmp, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@contextmanager
def exclusive_lock(path, what: str, *, remove: bool = False):
    """Hold an exclusive ``flock`` on the file ``path`` (created if missing) while the block runs.

    A second writer gets a UserError naming the holder at once (two ``train`` runs on one ``--output`` raced:
    the second replaced the first's finished ``sft/``). The lock goes with the process, so a kill frees it.
    ``remove``: delete the lock file when done.
    """
    import fcntl
    import socket

    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        f = open(path, "a+", encoding="utf-8")
    except OSError as err:
        raise UserError(f"cannot write {path.parent}: {err.strerror}") from None
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        holder = f.read().strip() or "another process"
        f.close()
        raise UserError(f"{what} is being written by {holder} (lock {path}); wait for it or use another "
                        f"output") from None
    try:
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
        f.flush()
        yield
    finally:
        if remove:
            path.unlink(missing_ok=True)
        fcntl.flock(f, fcntl.LOCK_UN)
        f.close()


def write_text(path, text: str) -> None:
    with atomic_open(path, "w", encoding="utf-8") as f:
        f.write(text)


def write_json(path, obj, *, indent: int | None = 2) -> None:
    """Atomic JSON; a NaN or an infinity is an error (python would write ``NaN``, which is not JSON)."""
    try:
        text = json.dumps(obj, indent=indent, sort_keys=False, allow_nan=False)
    except ValueError:
        raise ValueError(f"{path}: refusing to write a non-finite number into JSON") from None
    write_text(path, text + "\n")


def write_jsonl(path, rows) -> None:
    """Atomic JSONL, one compact object per line; a non-finite number is an error (as :func:`write_json`)."""
    with atomic_open(path, "w", encoding="utf-8") as f:
        for row in rows:
            try:
                f.write(json.dumps(row, separators=(",", ":"), allow_nan=False) + "\n")
            except ValueError:
                raise ValueError(f"{path}: refusing to write a non-finite number into JSON") from None


def _parse(text: str, where: str):
    try:
        return loads(text)
    except json.JSONDecodeError as err:
        raise UserError(f"{where}: not valid JSON ({err.msg} at line {err.lineno}, column {err.colno})") from None
    except DuplicateKeyError as err:
        raise UserError(f"{where}: not valid JSON ({err})") from None


def read_json(path, what: str = "file"):
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{what} not found: {path}")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise UserError(f"{path}: not UTF-8 text") from None
    return _parse(text, str(path))


def read_jsonl(path, what: str = "file") -> list:
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{what} not found: {path}")
    rows = []
    try:
        with open(path, encoding="utf-8") as f:
            for lineno, line in enumerate(f, 1):
                if line.strip():
                    rows.append(_parse(line, f"{path}:{lineno}"))
    except UnicodeDecodeError:
        raise UserError(f"{path}: not UTF-8 text") from None
    return rows
