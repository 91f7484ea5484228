"""Byte-stable ``.npz`` writing (``np.savez`` stamps the current time into the zip), streamed in chunks.

The files are ordinary npz archives (DEFLATE-compressed members, no pickles): ``np.load(path)`` reads them.
"""

from __future__ import annotations

import zipfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from llavida_core.io import atomic_open

_FIXED_TIME = (1980, 1, 1, 0, 0, 0)


def write_npz(path, members: list[tuple[str, np.dtype, tuple, Iterable[np.ndarray]]], *,
              compresslevel: int = 1) -> None:
    """Write ``members`` = ``[(name, dtype, shape, chunks)]``; the chunks concatenate along axis 0 to ``shape``.

    Each chunk is converted to ``dtype`` and written in C order as it comes, so the whole array is never in
    memory. The output is atomic and depends only on the data.
    """
    with atomic_open(path, "wb") as raw, \
            zipfile.ZipFile(raw, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=compresslevel) as zf:
        for name, dtype, shape, chunks in members:
            dtype = np.dtype(dtype)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_FIXED_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            with zf.open(info, "w", force_zip64=True) as f:
                header = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
                          "shape": tuple(int(s) for s in shape)}
                np.lib.format.write_array_header_1_0(f, header)
                rows = 0
                for chunk in chunks:
                    chunk = np.ascontiguousarray(np.asarray(chunk).astype(dtype, copy=False))
                    if chunk.shape[1:] != tuple(shape[1:]):
                        raise ValueError(f"{name}: chunk shape {chunk.shape} does not fit {shape}")
                    rows += chunk.shape[0]
                    f.write(chunk.tobytes())
                if rows != shape[0]:
                    raise ValueError(f"{name}: wrote {rows} rows, header says {shape[0]}")


def save_arrays(path, arrays: dict[str, np.ndarray]) -> None:
    """Byte-stable replacement of ``np.savez_compressed`` for in-memory arrays."""
    write_npz(Path(path), [(k, np.asarray(v).dtype, np.asarray(v).shape, [np.asarray(v)]) for k, v in arrays.items()])
