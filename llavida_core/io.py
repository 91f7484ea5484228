"""Atomic file writes (a crash never leaves a half-written output) and small readers with clear errors."""

from __future__ import annotations

import errno
import json
import os
import re
import stat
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


_DECODER = json.JSONDecoder(object_pairs_hook=_unique_keys, parse_constant=_reject_constant)


def loads(text: str):
    """``json.loads`` that refuses duplicate keys and NaN / Infinity (not JSON; python writes them)."""
    return _DECODER.decode(text)  # one decoder for every call: json.loads with hooks builds one per line


# A write that fails for lack of space is the user's disk, not a bug: one line naming the file.
_NO_SPACE = (errno.ENOSPC, errno.EDQUOT)


@contextmanager
def atomic_open(path, mode: str = "w", **kwargs):
    """Write to a temporary file beside ``path`` and rename it into place on success; on any failure the
    temporary file is removed and ``path`` is left as it was."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as err:
        raise UserError(f"cannot write {path}: {err.strerror}") from None
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; outputs get the usual permissions
    try:
        with open(tmp, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        Path(tmp).unlink(missing_ok=True)
        if err.errno in _NO_SPACE:
            raise UserError(f"cannot write {path}: {err.strerror} (nothing was written)") from None
        raise
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


_LOCK_TEXT = re.compile(r"pid \d+ on \S*\n?")


def _open_lock(path: Path) -> int:
    """The lock file's descriptor: never through a symlink, only a regular file with one name that is empty
    or holds a llavida lock's text (a planted file is refused, never truncated)."""
    flags = os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, flags, 0o666)
    except OSError as err:
        if err.errno == errno.ELOOP:
            raise UserError(f"lock {path} is a symbolic link; refusing to follow it (remove it)") from None
        raise UserError(f"cannot write {path.parent}: {err.strerror}") from None
    st = os.fstat(fd)
    text = os.pread(fd, 256, 0) if stat.S_ISREG(st.st_mode) else b""
    if not stat.S_ISREG(st.st_mode) or st.st_nlink > 1 or \
            (st.st_size and (st.st_size > 255 or not _LOCK_TEXT.fullmatch(text.decode("utf-8", "replace")))):
        os.close(fd)
        raise UserError(f"lock {path} exists and is not a llavida lock file; refusing to write it (remove it)")
    return fd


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
    f = os.fdopen(_open_lock(path), "r+", encoding="utf-8")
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


def dumps(obj, *, indent: int | None = None, where: str = "output") -> str:
    """``json.dumps`` that refuses NaN and infinity (python would write ``NaN``, which is not JSON)."""
    try:
        return json.dumps(obj, indent=indent, allow_nan=False)
    except ValueError:
        raise ValueError(f"{where}: refusing to write a non-finite number into JSON") from None


def write_text(path, text: str) -> None:
    with atomic_open(path, "w", encoding="utf-8") as f:
        f.write(text)


def write_json(path, obj, *, indent: int | None = 2) -> None:
    """Atomic JSON; a NaN or an infinity is an error (python would write ``NaN``, which is not JSON)."""
    write_text(path, dumps(obj, indent=indent, where=str(path)) + "\n")


def write_jsonl(path, rows) -> None:
    """Atomic JSONL, one compact object per line; a non-finite number is an error (as :func:`write_json`)."""
    with atomic_open(path, "w", encoding="utf-8") as f:
        for row in rows:
            try:
                f.write(json.dumps(row, separators=(",", ":"), allow_nan=False) + "\n")
            except ValueError:
                raise ValueError(f"{path}: refusing to write a non-finite number into JSON") from None


@contextmanager
def _json_errors(where: str):
    """A JSON decoding error inside the block as one UserError line naming ``where``."""
    try:
        yield
    except json.JSONDecodeError as err:
        raise UserError(f"{where}: not valid JSON ({err.msg} at line {err.lineno}, column {err.colno})") from None
    except DuplicateKeyError as err:
        raise UserError(f"{where}: not valid JSON ({err})") from None
    except RecursionError:  # json's decoder recurses once per level: [[[[...]]]] 100k deep overflows it
        raise UserError(f"{where}: not valid JSON (nested too deeply)") from None


def _parse(text: str, where: str):
    with _json_errors(where):
        return loads(text)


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
    return list(iter_jsonl(path, what))


def iter_jsonl(path, what: str = "file"):
    """The rows of a JSONL file one at a time (a caller that drops rows holds only those it keeps)."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{what} not found: {path}")
    try:
        with open(path, encoding="utf-8") as f:
            for lineno, line in enumerate(f, 1):
                if line.strip():
                    yield _parse(line, f"{path}:{lineno}")
    except UnicodeDecodeError:
        raise UserError(f"{path}: not UTF-8 text") from None


_JSON_SPACE = re.compile(r"[ \t\n\r]*")


def iter_object(text: str, where: str):
    """The ``(key, value)`` pairs of the JSON object ``text``, decoded one value at a time, so that a caller
    can drop the values it does not keep: a whole-document parse held about 16x the file in memory (1.4 GB
    for 10**6 trajectories). Refusals as :func:`loads` (a key repeated at the top level is the caller's to
    check). Text that is valid JSON but not an object yields ``(None, document)`` once."""
    with _json_errors(where):
        i = _JSON_SPACE.match(text).end()
        if text[i:i + 1] != "{":
            yield None, loads(text)
            return
        i = _JSON_SPACE.match(text, i + 1).end()
        while text[i:i + 1] != "}":
            if text[i:i + 1] != '"':
                raise json.JSONDecodeError("Expecting property name enclosed in double quotes", text, i)
            key, i = _DECODER.raw_decode(text, i)
            i = _JSON_SPACE.match(text, i).end()
            if text[i:i + 1] != ":":
                raise json.JSONDecodeError("Expecting ':' delimiter", text, i)
            value, i = _DECODER.raw_decode(text, _JSON_SPACE.match(text, i + 1).end())
            yield key, value
            i = _JSON_SPACE.match(text, i).end()
            if text[i:i + 1] == ",":
                i = _JSON_SPACE.match(text, i + 1).end()
                if text[i:i + 1] == "}":
                    raise json.JSONDecodeError("Illegal trailing comma before end of object", text, i)
            elif text[i:i + 1] != "}":
                raise json.JSONDecodeError("Expecting ',' delimiter", text, i)
        end = _JSON_SPACE.match(text, i + 1).end()
        if end != len(text):
            raise json.JSONDecodeError("Extra data", text, end)
