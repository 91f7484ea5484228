"""Reading a built NuScenes-TP directory (the API the training and evaluation code use).

    ds = load_dataset("DS")
    ds.options.prompt.layout              # the build's options (data/options.py), either metadata version
    recs = ds.records("train")            # list of record dicts, scenes in name order
    ds.image_path(recs[0], "CAM_FRONT")   # absolute path under the dataroot
    gt = ds.gt("val"); gt.traj; gt.occ_uniad  # npz arrays, maps unpacked on first access
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from llavida_core.data.occupancy import unpack
from llavida_core.data.options import BuildOptions, nest_v1
from llavida_core.errors import UserError
from llavida_core.guard import is_inside
from llavida_core.io import read_json, read_jsonl

SPLITS = ("train", "val")


class SplitGT:
    """``DS/gt/<split>.npz``: arrays loaded on first access; ``occ_*`` unpacked to bool (N, 6, 200, 200)."""

    def __init__(self, path: Path) -> None:
        if not path.is_file():
            raise UserError(f"GT file not found: {path}")
        self.path = path
        self._npz = np.load(path, allow_pickle=False)

    def __len__(self) -> int:
        return len(self.tokens)

    def _get(self, name: str) -> np.ndarray:
        if name not in self._npz.files:
            raise UserError(f"{self.path}: missing array {name}")
        return self._npz[name]

    @cached_property
    def tokens(self) -> list[str]:
        return [str(t) for t in self._get("tokens")]

    @cached_property
    def traj(self) -> np.ndarray:
        return self._get("traj")

    @cached_property
    def traj_mask(self) -> np.ndarray:
        return self._get("traj_mask")

    @cached_property
    def meta_actions(self) -> np.ndarray:
        return self._get("meta_actions")

    @cached_property
    def meta_actions_cumulative(self) -> np.ndarray:
        return self._get("meta_actions_cumulative")

    @cached_property
    def occ_uniad_packed(self) -> np.ndarray:
        return self._get("occ_uniad")

    @cached_property
    def occ_stp3_packed(self) -> np.ndarray:
        return self._get("occ_stp3")

    @cached_property
    def occ_uniad(self) -> np.ndarray:
        return unpack(self.occ_uniad_packed)

    @cached_property
    def occ_stp3(self) -> np.ndarray:
        return unpack(self.occ_stp3_packed)

    def index(self, token: str) -> int:
        try:
            return self.tokens.index(token)
        except ValueError:
            raise UserError(f"{self.path}: no sample token {token}") from None


class Dataset:
    """A NuScenes-TP dataset directory: ``metadata.json``, ``records/<split>/*.jsonl``, ``gt/<split>.npz``."""

    def __init__(self, root) -> None:
        self.root = Path(root)
        meta = read_json(self.root / "metadata.json", "dataset metadata")
        version = meta.get("schema_version") if isinstance(meta, dict) else None
        if version not in (1, 2):
            raise UserError(f"{self.root / 'metadata.json'}: unsupported schema_version {version!r}")
        self.metadata = meta if version == 2 else upgrade_v1(meta)
        try:
            self.dataroot = Path(self.metadata["dataroot"])
            self.options = BuildOptions.model_validate(self.metadata["options"])
        except (KeyError, TypeError, ValidationError) as err:
            raise UserError(f"{self.root / 'metadata.json'}: not a dataset's metadata ({_first(err)})") from None
        self._gt: dict[str, SplitGT] = {}

    @property
    def perception_source(self) -> str:
        """The perception the prompts' objects came from (``gt``, or e.g. ``bevformer:/abs/results.json``)."""
        return self.metadata.get("perception", {}).get("source") or self.options.perception

    @property
    def splits(self) -> list[str]:
        return [s for s in SPLITS if s in self.metadata.get("splits", {})]

    def has_split(self, split: str) -> bool:
        folder = self.root / "records" / split
        return folder.is_dir() and any(folder.glob("*.jsonl"))

    def _check_split(self, split: str) -> None:
        if split not in self.splits:
            raise UserError(f"{self.root}: no split {split!r} (has: {', '.join(self.splits) or 'none'})")

    def record_files(self, split: str) -> list[Path]:
        self._check_split(split)
        return sorted((self.root / "records" / split).glob("*.jsonl"))

    def records(self, split: str) -> list[dict]:
        """A split's records, scenes in file-name order ([] for a split the build found no keyframes in)."""
        return [r for f in self.record_files(split) for r in read_jsonl(f, "record file")]

    def image_path(self, record: dict, view: str) -> Path:
        """The image's path under the dataroot; a record (of a tampered dataset) naming a path outside it is
        refused: ``predict`` opened ``../../etc/...`` as a camera image."""
        cams = record.get("cameras") or {}
        if not isinstance(cams, dict) or not isinstance(cams.get(view), dict):
            raise UserError(f"record {record.get('sample_token')}: no camera {view!r}")
        path = cams[view].get("path")
        if not is_inside(self.dataroot, path):
            raise UserError(f"{self.root}: record {record.get('sample_token')} camera {view} path {path!r} is not "
                            f"a path inside the dataroot {self.dataroot}")
        return self.dataroot / path

    def gt(self, split: str) -> SplitGT:
        self._check_split(split)
        if split not in self._gt:
            self._gt[split] = SplitGT(self.root / "gt" / f"{split}.npz")
        return self._gt[split]


def upgrade_v1(meta: dict) -> dict:
    """A version-1 ``metadata.json`` in version 2's shape (same content: the prompt options nested, the
    thresholds and the rejection policy inside ``options``, perception's resolution in ``perception``)."""
    out = dict(meta)
    options = dict(meta.get("options") or {})
    details = options.pop("perception_details", None)
    annotator = dict(meta.get("annotator") or {})
    if "thresholds" in meta:
        options["thresholds"] = out.pop("thresholds")
    if "on_rejected" in annotator:
        options["on_rejected"] = annotator.pop("on_rejected")
    if annotator.get("name") in ("template", "openai"):
        options["annotator"] = annotator["name"]
    out.update(schema_version=2, options=nest_v1(options), annotator=annotator,
               perception={"source": options.get("perception", "gt"), "details": details})
    return out


def _first(err: Exception) -> str:
    if isinstance(err, ValidationError):
        first = err.errors()[0]
        return f"options.{'.'.join(map(str, first['loc']))}: {first['msg']}"
    return f"missing {err}" if isinstance(err, KeyError) else str(err)


def load_dataset(ds_dir) -> Dataset:
    return Dataset(ds_dir)
