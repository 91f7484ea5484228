"""Ground truth for the evaluator: the in-memory form, the llavida npz layout, and the Agent-Driver pickles.

Occupancy is kept bit-packed along the last axis (``np.packbits(maps, axis=-1)``: (N, 6, 200, 25) uint8)
in the stored layouts of docs/metrics.md: UniAD rows forward / columns right, ST-P3 rows reversed.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from llavida_core.errors import UserError
from llavida_core.evaluation.metrics import GRID, N_STEPS, PACKED_WIDTH, PROTOCOLS
from llavida_core.evaluation.safe_pickle import safe_load
from llavida_core.io import atomic_open

AGENTDRIVER_FILES = {"traj": "gt_traj.pkl", "mask": "gt_traj_mask.pkl", "stp3": "stp3_gt_seg.pkl",
                     "uniad": "uniad_gt_seg.pkl"}
GT_FORMATS = ("llavida", "agentdriver")


@dataclass
class GroundTruth:
    tokens: list[str]
    traj: np.ndarray  # (N, 6, 2) BEV
    traj_mask: np.ndarray  # (N, 6, 2)
    occ: dict[str, np.ndarray] = field(default_factory=dict)  # protocol -> packed stored maps
    occ_source: dict[str, str] = field(default_factory=dict)  # protocol -> "agentdriver:stp3_gt_seg.pkl"
    meta_actions: np.ndarray | None = None  # (N, 3, 2) str, per interval
    meta_actions_cumulative: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.tokens)

    def index(self) -> dict[str, int]:
        return {t: i for i, t in enumerate(self.tokens)}

    def dense_maps(self, protocol: str, i: int) -> np.ndarray:
        """One sample's (6, 200, 200) bool maps in the stored layout (unpacked on demand)."""
        return np.unpackbits(self.occ[protocol][i], axis=-1, count=GRID).astype(bool)


def _drop_current(arr: np.ndarray, step_axis: int, what: str) -> np.ndarray:
    """GT arrays with 7 steps carry the current step first: drop it (docs/metrics.md "Inputs")."""
    if arr.shape[step_axis] == N_STEPS + 1:
        return np.take(arr, np.arange(1, N_STEPS + 1), axis=step_axis)
    if arr.shape[step_axis] != N_STEPS:
        raise UserError(f"{what}: step axis has length {arr.shape[step_axis]}, expected 6 (or 7)")
    return arr


def pack_maps(maps: np.ndarray) -> np.ndarray:
    """Dense (..., 200, 200) maps -> packed (..., 200, 25) uint8; any non-zero cell is occupied."""
    return np.packbits(np.asarray(maps) != 0, axis=-1)


# ---------------------------------------------------------------- llavida npz
def save_gt_npz(path, gt: GroundTruth) -> None:
    """Write ``DS/gt/<split>.npz`` (the dataset contract; both maps required)."""
    missing = [p for p in PROTOCOLS if p not in gt.occ]
    if missing:
        raise ValueError(f"GroundTruth lacks occupancy for {missing}")
    arrays = {"tokens": np.asarray(gt.tokens, dtype=str), "traj": np.asarray(gt.traj, np.float32),
              "traj_mask": np.asarray(gt.traj_mask, np.float32), "occ_uniad": gt.occ["uniad"],
              "occ_stp3": gt.occ["stp3"]}
    if gt.meta_actions is not None:
        arrays["meta_actions"] = np.asarray(gt.meta_actions, dtype=str)
    if gt.meta_actions_cumulative is not None:
        arrays["meta_actions_cumulative"] = np.asarray(gt.meta_actions_cumulative, dtype=str)
    with atomic_open(path, "wb") as f:
        np.savez_compressed(f, **arrays)


def _npz_maps(data, key: str, n: int, path: Path) -> np.ndarray:
    arr = data[key]
    what = f"{path}: {key}"
    if arr.ndim != 4 or arr.shape[0] != n or arr.shape[2] != GRID:
        raise UserError(f"{what} has shape {arr.shape}, expected ({n}, 6, 200, 25) packed uint8")
    if arr.shape[3] == GRID:  # dense bool maps are accepted too
        arr = pack_maps(arr)
    elif arr.shape[3] != PACKED_WIDTH or arr.dtype != np.uint8:
        raise UserError(f"{what} has shape {arr.shape} {arr.dtype}, expected ({n}, 6, 200, 25) uint8")
    return np.ascontiguousarray(_drop_current(arr, 1, what))


def load_gt_npz(path, protocols=PROTOCOLS) -> GroundTruth:
    """Read and check ``DS/gt/<split>.npz``: the one reader of that file (``Dataset.gt`` reads through it)."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"GT file not found: {path}")
    try:
        data = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as err:
        raise UserError(f"{path}: not a readable npz ({err})") from None
    with data:
        need = ["tokens", "traj", "traj_mask"] + [f"occ_{p}" for p in protocols]
        absent = [k for k in need if k not in data.files]
        if absent:
            raise UserError(f"{path}: missing array(s) {', '.join(absent)}")
        tokens = [str(t) for t in data["tokens"]]
        n = len(tokens)
        if len(set(tokens)) != n:
            raise UserError(f"{path}: tokens are not unique")
        traj = _drop_current(np.asarray(data["traj"]), 1, f"{path}: traj")
        mask = _drop_current(np.asarray(data["traj_mask"]), 1, f"{path}: traj_mask")
        for key, arr in (("traj", traj), ("traj_mask", mask)):
            if arr.shape != (n, N_STEPS, 2):
                raise UserError(f"{path}: {key} has shape {arr.shape}, expected ({n}, 6, 2)")
        occ = {p: _npz_maps(data, f"occ_{p}", n, path) for p in protocols}
        actions = {}
        for key in ("meta_actions", "meta_actions_cumulative"):
            if key in data.files:
                arr = np.asarray(data[key]).astype(str)
                if arr.shape != (n, 3, 2):
                    raise UserError(f"{path}: {key} has shape {arr.shape}, expected ({n}, 3, 2)")
                actions[key] = arr
    source = f"llavida:{path.parent.name}/{path.name}"
    return GroundTruth(tokens, traj, mask, occ, {p: source for p in protocols}, actions.get("meta_actions"),
                       actions.get("meta_actions_cumulative"))


# ---------------------------------------------------------------- Agent-Driver pickles
def _pack_hook(arr: np.ndarray):
    # Bit-pack every 200×200 map the moment it is read: 6019 dense maps would need 1.4 GB.
    if arr.ndim >= 2 and arr.shape[-2:] == (GRID, GRID):
        return _Packed(pack_maps(arr))
    return arr


class _Packed:
    __slots__ = ("bits",)

    def __init__(self, bits: np.ndarray):
        self.bits = bits


def _token_dict(obj, path: Path) -> dict:
    if not isinstance(obj, dict) or not all(isinstance(k, str) for k in obj):
        raise UserError(f"{path}: expected a dict of sample token -> array")
    return obj


def _one_sample(value, shape_tail: tuple, path: Path, token: str, maps: bool = False) -> np.ndarray:
    what = f"{path}: token {token}"
    if maps != isinstance(value, _Packed):
        shown = np.shape(value.bits) if isinstance(value, _Packed) else np.shape(value)
        raise UserError(f"{what}: shape {shown}, expected (1, 6, {'200, 200' if maps else '2'})")
    arr = value.bits if maps else np.asarray(value)
    if arr.ndim == len(shape_tail) + 2 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim != len(shape_tail) + 1 or arr.shape[1:] != shape_tail:
        shown = arr.shape[:-1] + (GRID,) if maps else arr.shape
        raise UserError(f"{what}: shape {shown} does not match (1, 6, {'200, 200' if maps else '2'})")
    return _drop_current(arr, 0, what)


def load_gt_agentdriver(gt_dir, protocols=PROTOCOLS) -> GroundTruth:
    """Read ``gt_traj.pkl``, ``gt_traj_mask.pkl`` and the requested ``*_gt_seg.pkl`` (restricted loader)."""
    gt_dir = Path(gt_dir)
    if not gt_dir.is_dir():
        raise UserError(f"GT directory not found: {gt_dir}")
    traj_path, mask_path = gt_dir / AGENTDRIVER_FILES["traj"], gt_dir / AGENTDRIVER_FILES["mask"]
    trajs = _token_dict(safe_load(traj_path, what="GT file"), traj_path)
    masks = _token_dict(safe_load(mask_path, what="GT file"), mask_path)
    tokens = list(trajs)  # the reference loops over the GT trajectory dict, in its order
    if not tokens:
        raise UserError(f"{traj_path}: holds no tokens")
    traj = np.stack([_one_sample(trajs[t], (2,), traj_path, t) for t in tokens])
    lacking = [t for t in tokens if t not in masks]
    if lacking:
        raise UserError(f"{mask_path}: no mask for GT token {lacking[0]} ({len(lacking)} token(s) lack one)")
    mask = np.stack([_one_sample(masks[t], (2,), mask_path, t) for t in tokens])
    occ, source = {}, {}
    for protocol in protocols:
        seg_path = gt_dir / AGENTDRIVER_FILES[protocol]
        seg = _token_dict(safe_load(seg_path, array_hook=_pack_hook, what="GT file"), seg_path)
        lacking = [t for t in tokens if t not in seg]
        if lacking:
            raise UserError(f"{seg_path}: no map for GT token {lacking[0]} ({len(lacking)} token(s) lack one)")
        occ[protocol] = np.stack([_one_sample(seg[t], (GRID, PACKED_WIDTH), seg_path, t, maps=True)
                                  for t in tokens])
        del seg
        source[protocol] = f"agentdriver:{AGENTDRIVER_FILES[protocol]}"
    return GroundTruth(tokens, traj, mask, occ, source)


def _stream_dict_pickle(path: Path, items) -> None:
    """Pickle ``{key: value}`` one item at a time, so only one value is ever in memory in dense form.

    Protocol 3 memoises with explicit indices (BINPUT): each item is pickled with a fresh memo whose gets
    follow their puts inside the same item, so the concatenation loads as one ordinary dict pickle.
    """
    with atomic_open(path, "wb") as f:
        f.write(pickle.PROTO + bytes([3]) + pickle.EMPTY_DICT)
        for key, value in items:
            for obj in (key, value):
                f.write(pickle.dumps(obj, protocol=3)[2:-1])  # strip PROTO header and STOP
            f.write(pickle.SETITEM)
        f.write(pickle.STOP)


def export_agentdriver(gt: GroundTruth, out_dir) -> list[Path]:
    """Write the Agent-Driver layout: token -> (1, 6, 2) trajectories / masks, (1, 6, 200, 200) maps.

    Maps are written in the stored layouts (ST-P3 rows reversed) as uint8, one token at a time.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []

    def write(kind: str, items) -> None:
        path = out_dir / AGENTDRIVER_FILES[kind]
        _stream_dict_pickle(path, items)
        written.append(path)

    write("traj", ((t, np.asarray(gt.traj[i], np.float32)[None]) for i, t in enumerate(gt.tokens)))
    write("mask", ((t, np.asarray(gt.traj_mask[i], np.float32)[None]) for i, t in enumerate(gt.tokens)))
    for protocol in PROTOCOLS:
        if protocol in gt.occ:
            write(protocol, ((t, gt.dense_maps(protocol, i).astype(np.uint8)[None])
                             for i, t in enumerate(gt.tokens)))
    return written


def load_gt(gt_dir, gt_format: str = "llavida", split: str = "val", protocols=PROTOCOLS) -> GroundTruth:
    """``llavida``: ``gt_dir/gt/<split>.npz`` (``gt_dir`` is the dataset); ``agentdriver``: the four pickles."""
    protocols = tuple(protocols)
    if gt_format == "llavida":
        gt_dir = Path(gt_dir)
        path = gt_dir / "gt" / f"{split}.npz"
        if not path.is_file() and gt_dir.suffix == ".npz":
            path = gt_dir
        return load_gt_npz(path, protocols)
    if gt_format == "agentdriver":
        return load_gt_agentdriver(gt_dir, protocols)
    raise UserError(f"unknown GT format {gt_format!r}; known: {', '.join(GT_FORMATS)}")
