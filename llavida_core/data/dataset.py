"""Reading a built NuScenes-TP directory (the API the training and evaluation code use).

    ds = load_dataset("DS")
    ds.metadata["options"]["layout"]
    recs = ds.records("train")            # list of record dicts, scenes in name order
    ds.image_path(recs[0], "CAM_FRONT")   # absolute path under the dataroot
    gt = ds.gt("val"); gt.traj; gt.occ_uniad  # npz arrays, maps unpacked on first access
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path

import numpy as np

from llavida_core.data.occupancy import unpack
from llavida_core.errors import UserError
from llavida_core.io import read_json, read_jsonl
from llavida_core.prompts import Ablations, PromptOptions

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
    def __init__(self, root) -> None:
        self.root = Path(root)
        self.metadata = read_json(self.root / "metadata.json", "dataset metadata")
        if self.metadata.get("schema_version") != 1:
            raise UserError(f"{self.root / 'metadata.json'}: unsupported schema_version "
                            f"{self.metadata.get('schema_version')!r}")
        self.dataroot = Path(self.metadata["dataroot"])
        self._gt: dict[str, SplitGT] = {}

    @property
    def splits(self) -> list[str]:
        return [s for s in SPLITS if s in self.metadata.get("splits", {})]

    def _check_split(self, split: str) -> None:
        if split not in self.splits:
            raise UserError(f"{self.root}: no split {split!r} (has: {', '.join(self.splits) or 'none'})")

    def record_files(self, split: str) -> list[Path]:
        self._check_split(split)
        return sorted((self.root / "records" / split).glob("*.jsonl"))

    def records(self, split: str) -> list[dict]:
        out = []
        for f in self.record_files(split):
            out.extend(read_jsonl(f, "record file"))
        return out

    def image_path(self, record: dict, view: str) -> Path:
        try:
            return self.dataroot / record["cameras"][view]["path"]
        except KeyError:
            raise UserError(f"record {record.get('sample_token')} has no camera {view!r}") from None

    def gt(self, split: str) -> SplitGT:
        self._check_split(split)
        if split not in self._gt:
            self._gt[split] = SplitGT(self.root / "gt" / f"{split}.npz")
        return self._gt[split]

    def prompt_options(self) -> PromptOptions:
        """The prompt options the records were rendered with (to re-render or to check at prediction)."""
        o = self.metadata["options"]
        return PromptOptions(layout=o["layout"], views=o["views"], variant=o["prompt_variant"],
                             ablations=Ablations(**o["ablations"]), object_history=o.get("object_history", False),
                             answer_format=o.get("answer_format", "canonical"),
                             history_format=o.get("history_format", "waypoints"),
                             instruction=o.get("instruction", "paper"))


def load_dataset(ds_dir) -> Dataset:
    return Dataset(ds_dir)
