"""Per-sample scores kept beside the averages, so any two systems can be paired on the same tokens
(docs/metrics.md "Per-sample scores": the file format).

``<name>_per_sample.npz`` (byte-stable, no pickles): ``tokens`` (N,) unicode; per protocol ``<p>_l2``
(N, 6) float64 and ``<p>_collision`` (N, 6) bool (GT-colliding steps already excluded); ``parsed`` (N,)
bool (false: the answer did not parse and was scored as standing still). With a map: ``map_scored`` (N,)
bool and, zero where not scored, ``curb`` (N, 6) bool, ``dac`` (N,) bool and ``pdms`` (N,) float64.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from llavida_core.errors import UserError
from llavida_core.evaluation import protocols
from llavida_core.evaluation.metrics import HORIZON_STEPS, N_STEPS, PROTOCOLS

MAP_KEYS = ("map_scored", "curb", "dac", "pdms")


def from_evaluation(evaluation, gt, parsed: np.ndarray | None = None, map_values: dict | None = None) -> dict:
    """The per-sample arrays of an :class:`~llavida_core.evaluation.evaluator.Evaluation`."""
    rows = evaluation.gt_index
    out: dict[str, np.ndarray] = {"tokens": np.array([gt.tokens[i] for i in rows], dtype=np.str_)}
    for protocol, values in evaluation.per_sample.items():
        out[f"{protocol}_l2"] = np.asarray(values["l2"], dtype=np.float64)
        out[f"{protocol}_collision"] = np.asarray(values["box"], dtype=bool)
    out["parsed"] = np.ones(len(rows), dtype=bool) if parsed is None else np.asarray(parsed, dtype=bool)
    if map_values is not None and "curb" in map_values:
        n, index = len(rows), map_values["index"]
        out["map_scored"] = np.asarray(map_values["scored"], dtype=bool)
        for key, shape, dtype in (("curb", (n, N_STEPS), bool), ("dac", (n,), bool), ("pdms", (n,), np.float64)):
            arr = np.zeros(shape, dtype=dtype)
            arr[index] = map_values[key]
            out[key] = arr
    return out


def write(path, arrays: dict) -> None:
    from llavida_core.data.npz import save_arrays

    save_arrays(path, arrays)


def _check(path: Path, arrays: dict) -> dict:
    tokens = arrays.get("tokens")
    if tokens is None or tokens.ndim != 1 or tokens.dtype.kind != "U":
        raise UserError(f"{path}: field 'tokens' must be a 1-D array of strings")
    n = len(tokens)
    if len(set(tokens.tolist())) != n:
        raise UserError(f"{path}: field 'tokens' repeats a token")
    expect = {"parsed": ((n,), "b")}
    for p in PROTOCOLS:
        if f"{p}_l2" in arrays:
            expect[f"{p}_l2"] = ((n, N_STEPS), "f")
            expect[f"{p}_collision"] = ((n, N_STEPS), "b")
    if "map_scored" in arrays:
        expect.update({"map_scored": ((n,), "b"), "curb": ((n, N_STEPS), "b"), "dac": ((n,), "b"),
                       "pdms": ((n,), "f")})
    for key, (shape, kind) in expect.items():
        arr = arrays.get(key)
        if arr is None or arr.shape != shape or arr.dtype.kind != kind:
            got = "missing" if arr is None else f"{arr.dtype} {arr.shape}"
            raise UserError(f"{path}: field {key!r} must be {'bool' if kind == 'b' else 'float'} {shape}, got {got}")
        if kind == "f" and not np.isfinite(arr).all():
            raise UserError(f"{path}: field {key!r} holds NaN or infinity")
        if kind == "f" and (arr < 0).any():
            raise UserError(f"{path}: field {key!r} holds a negative value")
    extra = sorted(set(arrays) - set(expect) - {"tokens"})
    if extra:
        raise UserError(f"{path}: unknown field {extra[0]!r}")
    return arrays


def read(path) -> dict:
    """A per-sample file, checked: one line naming the file and field otherwise."""
    import zipfile

    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such per-sample file")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise UserError(f"{path}: not a per-sample file ({str(e).splitlines()[0] if str(e) else type(e).__name__})")
    return _check(path, arrays)


def _sample_avg(values: np.ndarray, protocol: str) -> np.ndarray:
    """(N,) the mean over the 1/2/3 s horizons of (N, 6) per-step values, as the protocol reads a horizon."""
    if not protocols.get(protocol).cumulative:
        return values[:, list(HORIZON_STEPS)].mean(axis=1)
    return np.mean([values[:, : k + 1].mean(axis=1) for k in HORIZON_STEPS], axis=0)


def sample_avg_l2(arrays: dict, protocol: str) -> np.ndarray:
    """(N,) each sample's avg L2 under the protocol; their mean is the reported ``l2.avg``."""
    return _sample_avg(arrays[f"{protocol}_l2"], protocol)


def sample_avg_collision(arrays: dict, protocol: str) -> np.ndarray:
    """(N,) each sample's avg collision rate (%) under the protocol; their mean is ``collision.avg``."""
    return 100.0 * _sample_avg(arrays[f"{protocol}_collision"].astype(np.float64), protocol)


def shared(a: dict, b: dict, what_a: str = "a", what_b: str = "b") -> tuple[np.ndarray, np.ndarray]:
    """Row indices of a and b on their shared tokens (in a's order); none shared: one line."""
    index_b = {t: i for i, t in enumerate(b["tokens"].tolist())}
    rows_a = [i for i, t in enumerate(a["tokens"].tolist()) if t in index_b]
    if not rows_a:
        raise UserError(f"{what_a} and {what_b} share no sample token: they cannot be paired")
    rows_b = [index_b[a["tokens"][i]] for i in rows_a]
    return np.asarray(rows_a, dtype=np.int64), np.asarray(rows_b, dtype=np.int64)
