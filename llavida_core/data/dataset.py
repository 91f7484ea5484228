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
    """``DS/gt/<split>.npz`` under the names of the data API, read (and checked) by the one reader of that file,
    the evaluator's ``load_gt_npz`` beside its writer; ``occ_*`` unpacked to bool (N, 6, 200, 200) on first
    access."""

    def __init__(self, path: Path) -> None:
        from llavida_core.evaluation.groundtruth import load_gt_npz  # inside: evaluation/ imports data/

        self.path = path
        self.ground_truth = load_gt_npz(path)

    def __len__(self) -> int:
        return len(self.tokens)

    def _actions(self, name: str) -> np.ndarray:
        value = getattr(self.ground_truth, name)
        if value is None:
            raise UserError(f"{self.path}: missing array {name}")
        return value

    @property
    def tokens(self) -> list[str]:
        return self.ground_truth.tokens

    @property
    def traj(self) -> np.ndarray:
        return self.ground_truth.traj

    @property
    def traj_mask(self) -> np.ndarray:
        return self.ground_truth.traj_mask

    @property
    def meta_actions(self) -> np.ndarray:
        return self._actions("meta_actions")

    @property
    def meta_actions_cumulative(self) -> np.ndarray:
        return self._actions("meta_actions_cumulative")

    @property
    def occ_uniad_packed(self) -> np.ndarray:
        return self.ground_truth.occ["uniad"]

    @property
    def occ_stp3_packed(self) -> np.ndarray:
        return self.ground_truth.occ["stp3"]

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

    def records(self, split: str) -> list[dict]:
        """A split's records, scenes in file-name order ([] for a split the build found no keyframes in)."""
        self._check_split(split)
        return read_records(self.root, split) if self.has_split(split) else []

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


def read_records(root, split: str) -> list[dict]:
    """``root/records/<split>/*.jsonl`` in file-name order, one record per keyframe: the one reader of record
    files, for ``Dataset.records`` and for what reads a dataset folder without its metadata (the baselines,
    the report's front views, the data digest, the labeler experiments)."""
    folder = Path(root) / "records" / split
    if not folder.is_dir():
        raise UserError(f"no records for split {split!r}: {folder} is not a directory")
    files = sorted(folder.glob("*.jsonl"))
    if not files:
        raise UserError(f"{folder}: no .jsonl record files")
    return [r for path in files for r in read_jsonl(path, "record file")]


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
