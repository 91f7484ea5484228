"""Where a command may write and what it may remove.

Outputs are checked before any work (a directory where a file goes, a file where a folder goes, an output
that is one of the command's inputs), and llavida removes only what a marker of its own proves it wrote;
anything else is a one-line :class:`UserError` naming the path.
"""

from __future__ import annotations

import os
import re
import shutil
from collections.abc import Iterable
from pathlib import Path

from llavida_core.errors import UserError

# A temporary file of :func:`llavida_core.io.atomic_open` (``.<name>.<random>.tmp``) left by a kill.
_TMP = re.compile(r"^\.(?P<name>.+)\.[A-Za-z0-9_]{8}\.tmp$")


def dataset_inputs(dataset) -> list[Path]:
    """What a command reading dataset ``DS`` must never write over: its metadata, records and GT."""
    if dataset is None:
        return []
    ds = Path(dataset)
    return [ds / "metadata.json", ds / "records", ds / "gt"]


def _writable_parent(path: Path, option: str) -> None:
    """The nearest existing ancestor of ``path`` is a folder this process can write into."""
    for parent in path.absolute().parents:
        if parent.exists() or parent.is_symlink():
            if not parent.is_dir():
                raise UserError(f"{option} {path}: {parent} is a file, not a folder")
            if not os.access(parent, os.W_OK | os.X_OK):
                raise UserError(f"{option} {path}: {parent} is not writable")
            return


def _not_an_input(path: Path, option: str, inputs: Iterable) -> None:
    """``path`` is none of ``inputs`` and lies in none of those that are folders (symlinks resolved)."""
    real = Path(os.path.realpath(path))
    for item in inputs:
        if item is None:
            continue
        source = Path(os.path.realpath(item))
        if real == source or (source.is_dir() and real.is_relative_to(source)):
            raise UserError(f"{option} {path} would overwrite the command's input {item}; choose another path")


def check_output_file(path, option: str = "--output", *, inputs: Iterable = ()) -> Path:
    """Refuse, before any work, an output file that is a folder, sits below a file, or is an input."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{option} {path} is a folder; give a file path")
    _writable_parent(path, option)
    _not_an_input(path, option, inputs)
    return path


def check_output_dir(path, option: str = "--output", *, inputs: Iterable = (), files: Iterable[str] = ()) -> Path:
    """Refuse, before any work, an output folder that is a file, sits below a file, or is (inside) an input;
    ``files``: the names that will be written in it (none may be a folder or an input)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"{option} {path} is a file, not a folder")
    inputs = list(inputs)
    _writable_parent(path, option)
    _not_an_input(path, option, inputs)
    for name in files:
        check_output_file(path / name, option, inputs=inputs)
    return path


def refuse_symlink(path: Path, what: str) -> None:
    if path.is_symlink():
        raise UserError(f"{path} is a symbolic link, not the {what} llavida made; refusing to follow it")


def remove_own_tree(path: Path, what: str) -> None:
    """Remove ``path``, a folder llavida made under its own name (never through a symlink planted there)."""
    refuse_symlink(path, what)
    if not path.exists():
        return
    if not path.is_dir():
        raise UserError(f"{path} is a file, not the {what} llavida made; move it away")
    shutil.rmtree(path)


def foreign_entry(root: Path, owned_files: set[str], owned_dirs: set[str]) -> Path | None:
    """The first entry under ``root`` (walked from each owned top folder) that llavida cannot prove it wrote.

    ``owned_files`` / ``owned_dirs``: paths relative to ``root`` (posix); a temporary file of an atomic write
    of an owned file counts as it; a symlink is never owned."""
    tops = sorted(d for d in owned_dirs if "/" not in d)
    for top in tops:
        start = root / top
        if start.is_symlink() or (start.exists() and not start.is_dir()):
            return start
        for dirpath, dirnames, filenames in os.walk(start):
            here = Path(dirpath)
            for name in sorted(dirnames):
                sub = here / name
                if sub.is_symlink() or sub.relative_to(root).as_posix() not in owned_dirs:
                    return sub
            for name in sorted(filenames):
                file = here / name
                rel = file.relative_to(root).as_posix()
                tmp = _TMP.match(name)
                if tmp:
                    rel = (here / tmp["name"]).relative_to(root).as_posix()
                if file.is_symlink() or rel not in owned_files:
                    return file
    return None


def is_atomic_leftover(name: str) -> bool:
    """Whether ``name`` is a temporary file an atomic write leaves when it is killed."""
    return _TMP.match(name) is not None
