"""The one way user pickles are read: a restricted unpickler.

It admits dicts, lists, tuples, strings, numbers, numpy arrays of plain dtypes and numpy scalars, the way
numpy 1.x (``numpy.core.multiarray._reconstruct``) and numpy 2.x (``numpy._core``) pickle them, and refuses
every other global with an error naming it. ``array_hook`` sees each array as it is built, so a caller can
shrink it at once (the GT loader bit-packs 200×200 maps while the file streams in).
"""

from __future__ import annotations

import pickle
from collections.abc import Callable
from pathlib import Path

import numpy as np

from llavida_core.errors import UserError

_ALLOWED_KINDS = set("biufcUS")  # bool, ints, floats, complex, str, bytes; never objects or void


class _NdarrayToken:
    """Stands in for ``numpy.ndarray``: accepted only as the class argument of ``_reconstruct``."""


_NDARRAY = _NdarrayToken()


def _checked_dtype(spec, align=False, copy=False):
    dtype = np.dtype(spec, align=bool(align))
    if dtype.kind not in _ALLOWED_KINDS or dtype.hasobject:
        raise pickle.UnpicklingError(f"numpy dtype {dtype!r} is not allowed (plain numbers and text only)")
    return dtype


class _PendingArray:
    """Built by ``_reconstruct``; BUILD hands it the array state, and it becomes a real array."""

    __slots__ = ("hook", "value")

    def __init__(self, hook):
        self.value = None
        self.hook = hook

    def __setstate__(self, state) -> None:
        if not isinstance(state, tuple) or len(state) != 5 or not isinstance(state[2], np.dtype):
            raise pickle.UnpicklingError("malformed numpy array state")
        _checked_dtype(state[2])
        arr = np.empty(0, dtype=np.uint8)
        arr.__setstate__(state)
        self.value = self.hook(arr) if self.hook is not None else arr


def _checked_scalar(dtype, data=None):
    if not isinstance(dtype, np.dtype):
        raise pickle.UnpicklingError("numpy scalar without a dtype")
    _checked_dtype(dtype)
    if not isinstance(data, bytes) or len(data) != dtype.itemsize:
        raise pickle.UnpicklingError("malformed numpy scalar")
    return np.frombuffer(data, dtype=dtype)[0]


class RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, array_hook: Callable[[np.ndarray], object] | None = None):
        super().__init__(file)
        self._hook = array_hook

    def _reconstruct(self, cls, shape, typecode):
        if cls is not _NDARRAY:
            raise pickle.UnpicklingError("only plain numpy.ndarray may be reconstructed")
        return _PendingArray(self._hook)

    def find_class(self, module: str, name: str):
        if module in ("numpy.core.multiarray", "numpy._core.multiarray"):
            if name == "_reconstruct":
                return self._reconstruct
            if name == "scalar":
                return _checked_scalar
        if module == "numpy" and name == "ndarray":
            return _NDARRAY
        if module == "numpy" and name == "dtype":
            return _checked_dtype
        raise pickle.UnpicklingError(
            f"refusing global {module}.{name}: only numpy arrays, dicts, lists and scalars are allowed")


MAX_DEPTH = 32  # containers inside containers; the formats we read nest 3 deep
MAX_NODES = 2_000_000  # distinct containers and arrays


class _Resolver:
    """Replaces pending arrays by arrays, resolving each container **once** (a memo by identity).

    Resolving memo-shared objects as a tree let a 427-byte pickle cost 843 MB and a 1.1 KB one never
    return; a container that contains itself raised RecursionError. Shared objects stay shared (as pickle
    made them); cycles, depth and the node count are refused with an UnpicklingError.
    """

    def __init__(self):
        self.done: dict[int, object] = {}
        self.active: set[int] = set()

    def __call__(self, obj, depth: int = 0):
        if isinstance(obj, _PendingArray):
            if obj.value is None:
                raise pickle.UnpicklingError("numpy array without its data")
            return obj.value
        if not isinstance(obj, (dict, list, tuple)):
            return obj
        key = id(obj)
        if key in self.done:
            return self.done[key]
        if key in self.active:
            raise pickle.UnpicklingError("a container contains itself (self-referencing pickle)")
        if depth >= MAX_DEPTH:
            raise pickle.UnpicklingError(f"containers nested deeper than {MAX_DEPTH}")
        if len(self.done) >= MAX_NODES:
            raise pickle.UnpicklingError(f"more than {MAX_NODES} containers")
        self.active.add(key)  # ids stay valid: the unpickled root keeps every container alive
        if isinstance(obj, dict):
            out = {k: self(v, depth + 1) for k, v in obj.items()}
        elif isinstance(obj, list):
            out = [self(v, depth + 1) for v in obj]
        else:
            out = tuple(self(v, depth + 1) for v in obj)
        self.active.discard(key)
        self.done[key] = out
        return out


def safe_load(path, array_hook: Callable[[np.ndarray], object] | None = None, what: str = "pickle"):
    """Load a pickle file through :class:`RestrictedUnpickler`; any refusal or damage is a UserError."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{what} not found: {path}")
    try:
        with open(path, "rb") as f:
            obj = RestrictedUnpickler(f, array_hook).load()
        return _Resolver()(obj)
    except pickle.UnpicklingError as err:
        raise UserError(f"{path}: {' '.join(str(err).split())}") from None
    except (EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError, MemoryError, OverflowError,
            UnicodeDecodeError, RecursionError) as err:
        raise UserError(f"{path}: not a readable pickle of numpy arrays ({type(err).__name__}: "
                        f"{' '.join(str(err).split())})") from None
