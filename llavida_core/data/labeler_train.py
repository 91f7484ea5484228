"""``llavida labeler train``: the model-based labeler (paper appendix A.1) fitted to expert labels.

A seeded subset of ``--samples`` train samples of a built dataset (the paper: 1,000) that have expert labels is
the training set; the dataset's val samples with expert labels are held out (without any, a seeded fifth of the
subset is). The inputs are the kinematics the builder gives every labeler (:func:`scene_kinematics`, read again
from the dataset's dataroot); only fully observed intervals count. Writes ``DIR/model.safetensors``,
``DIR/config.json`` and ``DIR/accuracy.json`` (held-out agreement with the expert labels per head and class, the
model's and, on the same intervals, the rule-based labeler's with the dataset's thresholds).
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from llavida_core.data.expert import (
    EXPERT_LATERAL,
    EXPERT_LONGITUDINAL,
    HEADS,
    ExpertLabels,
    agreement,
    read_expert,
)
from llavida_core.data.labelers import RuleLabeler, scene_kinematics
from llavida_core.data.model_labeler import (
    ACCURACY_FILE,
    CONFIG_FILE,
    FEATURES,
    FORMAT,
    FORMAT_VERSION,
    WEIGHTS_FILE,
    Architecture,
    file_sha256,
    interval_features,
)
from llavida_core.errors import UserError
from llavida_core.io import atomic_open, write_json
from llavida_core.labeler import N_INTERVALS, EgoWindow

HOLDOUT_SHARE = 0.2  # of the subset, when the dataset has no val sample with expert labels


@dataclass
class TrainSettings:
    samples: int = 1000
    seed: int = 0
    steps: int = 1000
    batch: int = 256
    lr: float = 3e-3
    arch: Architecture = field(default_factory=Architecture)


@dataclass
class Split:
    """Windows with their expert labels; ``intervals()`` gives the fully observed intervals as model rows."""

    windows: list[EgoWindow]
    labels: list[ExpertLabels]

    def intervals(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(x, missing, lateral class, longitudinal class, row index into interval_features) of every interval
        whose mask is 1."""
        x, missing = interval_features(self.windows)
        rows = [N_INTERVALS * i + k for i, w in enumerate(self.windows) for k, m in enumerate(w.mask()) if m]
        lat = [EXPERT_LATERAL.index(self.labels[r // N_INTERVALS].lateral[r % N_INTERVALS]) for r in rows]
        lon = [EXPERT_LONGITUDINAL.index(self.labels[r // N_INTERVALS].longitudinal[r % N_INTERVALS]) for r in rows]
        rows = np.array(rows, dtype=np.int64)
        return x[rows], missing[rows], np.array(lat, dtype=np.int64), np.array(lon, dtype=np.int64), rows


# ---------------------------------------------------------------- data
def _record_tokens(ds, split: str) -> list[str]:
    return [r["sample_token"] for r in ds.records(split)] if split in ds.splits else []


def _scene_tokens(nusc, scene: dict) -> set[str]:
    tok, seen = scene["first_sample_token"], set()
    while tok and tok not in seen:  # a next-cycle must not loop forever
        seen.add(tok)
        tok = nusc.get("sample", tok)["next"]
    return seen


def _windows(reader, splits: dict, wanted: set[str]) -> dict[str, EgoWindow]:
    """The windows of the ``wanted`` keyframes, scene by scene (only scenes holding one are read)."""
    out = {}
    pose_file = reader.dataroot / reader.version / "ego_pose.json"
    for split, scenes in splits.items():
        for scene in scenes:
            if not wanted & _scene_tokens(reader.nusc, scene):
                continue
            kin = scene_kinematics(reader.scene_poses(scene, split), pose_file)
            out.update({w.sample_token: w for w in kin.windows() if w.sample_token in wanted})
    return out


def load_splits(dataset_dir, expert_file, settings: TrainSettings) -> tuple[Split, Split, dict, object]:
    """(training subset, held-out split, what was chosen, the dataset's rule thresholds) from a dataset and an
    expert file."""
    from llavida_core.data.dataset import Dataset
    from llavida_core.data.nuscenes_reader import NuScenesReader

    ds = Dataset(dataset_dir)
    reader = NuScenesReader(ds.dataroot, ds.metadata.get("version"))
    known = {s["token"] for s in reader.nusc.sample}
    expert = read_expert(expert_file, known, f"the dataroot {ds.dataroot} of {dataset_dir}")
    train = [t for t in _record_tokens(ds, "train") if t in expert]
    if not train:
        raise UserError(f"{expert_file}: no train sample of {dataset_dir} has an expert label")
    rng = np.random.default_rng(settings.seed)
    subset = [train[i] for i in sorted(rng.permutation(len(train))[:settings.samples])]
    held = [t for t in _record_tokens(ds, "val") if t in expert]
    held_from = "val"
    if not held:
        n_out = max(1, round(HOLDOUT_SHARE * len(subset))) if len(subset) > 1 else 0
        if n_out == 0:
            raise UserError(f"{expert_file}: one labelled train sample and no labelled val sample: nothing to hold out")
        out_idx = set(rng.permutation(len(subset))[:n_out].tolist())
        held, held_from = [t for i, t in enumerate(subset) if i in out_idx], "train"
        subset = [t for i, t in enumerate(subset) if i not in out_idx]
    windows = _windows(reader, reader.scene_splits(), set(subset) | set(held))
    chosen = {"dataset": str(Path(dataset_dir).resolve()), "expert_file": str(Path(expert_file).resolve()),
              "expert_sha256": file_sha256(Path(expert_file)), "train_samples": len(subset),
              "train_available": len(train), "heldout_samples": len(held), "heldout_from": held_from}

    def split(tokens):
        return Split([windows[t] for t in tokens], [expert[t] for t in tokens])

    return split(subset), split(held), chosen, ds.options.thresholds


# ---------------------------------------------------------------- fitting
def _class_weights(y: np.ndarray, n: int):
    """Inverse square-root frequency (rare manoeuvres count, without drowning the common ones)."""
    import torch

    counts = np.bincount(y, minlength=n).astype(np.float64)
    w = np.where(counts > 0, np.sqrt(counts.sum() / np.maximum(counts, 1) / max(1, (counts > 0).sum())), 1.0)
    return torch.tensor(w, dtype=torch.float32)


def fit(x: np.ndarray, missing: np.ndarray, y_lat: np.ndarray, y_lon: np.ndarray, settings: TrainSettings):
    """A trained :class:`~llavida_core.data.labeler_net.LabelerNet` (seeded; AdamW, linear decay) and its last
    loss."""
    import torch

    from llavida_core.data.labeler_net import make_net

    torch.manual_seed(settings.seed)
    gen = torch.Generator().manual_seed(settings.seed)
    net = make_net(settings.arch.model_dump(), len(FEATURES), len(EXPERT_LATERAL), len(EXPERT_LONGITUDINAL))
    opt = torch.optim.AdamW(net.parameters(), lr=settings.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0 - s / max(1, settings.steps))
    loss_lat = torch.nn.CrossEntropyLoss(weight=_class_weights(y_lat, len(EXPERT_LATERAL)))
    loss_lon = torch.nn.CrossEntropyLoss(weight=_class_weights(y_lon, len(EXPERT_LONGITUDINAL)))
    xt, mt = torch.as_tensor(x), torch.as_tensor(missing)
    at, bt = torch.as_tensor(y_lat), torch.as_tensor(y_lon)
    net.train()
    loss = torch.zeros(())
    for _ in range(settings.steps):
        idx = torch.randint(0, len(xt), (min(settings.batch, len(xt)),), generator=gen)
        lat, lon = net(xt[idx], mt[idx])
        loss = loss_lat(lat, at[idx]) + loss_lon(lon, bt[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    net.eval()
    return net, float(loss.detach())


# ---------------------------------------------------------------- scoring
def score(net, split: Split, thresholds) -> dict:
    """The model's and the rule labeler's agreement with the expert on ``split``'s observed intervals."""
    from llavida_core.data.labeler_net import predict

    x, missing, y_lat, y_lon, rows = split.intervals()
    lat, lon = predict(net, x, missing)
    truth = [[EXPERT_LATERAL[a], EXPERT_LONGITUDINAL[b]] for a, b in zip(y_lat, y_lon)]
    model = [[EXPERT_LATERAL[a], EXPERT_LONGITUDINAL[b]] for a, b in zip(lat, lon)]
    rule = RuleLabeler().configure(thresholds).label_many(split.windows)
    rule_rows = [rule[r // N_INTERVALS].per_interval[r % N_INTERVALS] for r in rows]
    return {"intervals": len(rows), "model": agreement(model, truth), "rule": agreement(rule_rows, truth)}


# ---------------------------------------------------------------- saving
def save(out_dir: Path, net, settings: TrainSettings, trained: dict) -> dict:
    """``model.safetensors`` then ``config.json`` (which holds the weights' sha256), each written atomically."""
    from safetensors.torch import save as to_bytes

    data = to_bytes({k: v.detach().contiguous() for k, v in net.state_dict().items()})
    with atomic_open(out_dir / WEIGHTS_FILE, "wb") as f:
        f.write(data)
    config = {"format": FORMAT, "format_version": FORMAT_VERSION, "architecture": settings.arch.model_dump(),
              "lateral_labels": list(EXPERT_LATERAL), "longitudinal_labels": list(EXPERT_LONGITUDINAL),
              "features": list(FEATURES), "weights_sha256": hashlib.sha256(data).hexdigest(), "trained": trained}
    write_json(out_dir / CONFIG_FILE, config)
    return config


def check_own_folder(out_dir: Path) -> None:
    """Refuse, before any work, to overwrite ``model.safetensors`` / ``config.json`` / ``accuracy.json`` in a folder
    whose ``config.json`` does not prove an earlier ``labeler train`` wrote them (a user's model is never lost)."""
    present = [n for n in (WEIGHTS_FILE, CONFIG_FILE, ACCURACY_FILE) if (out_dir / n).exists() or
               (out_dir / n).is_symlink()]
    if not present:
        return
    config = out_dir / CONFIG_FILE
    try:
        own = (config.is_file() and not config.is_symlink() and config.stat().st_size < 1 << 20
               and json.loads(config.read_text(encoding="utf-8")).get("format") == FORMAT)
    except (OSError, ValueError, AttributeError):
        own = False
    if not own:
        raise UserError(f"--output {out_dir}: its {present[0]} was not written by `llavida labeler train`; "
                        f"choose another folder (nothing was written)")


def train_labeler(dataset_dir, expert_file, out_dir, settings: TrainSettings) -> dict:
    """Fit, score and save; returns ``accuracy.json``'s content."""
    from llavida_core.paths import check_output_dir, dataset_inputs

    out_dir = check_output_dir(out_dir, "--output", inputs=[*dataset_inputs(dataset_dir), expert_file],
                               files=(WEIGHTS_FILE, CONFIG_FILE, ACCURACY_FILE))
    check_own_folder(out_dir)
    t0 = time.perf_counter()
    train, held, chosen, thresholds = load_splits(dataset_dir, expert_file, settings)
    x, missing, y_lat, y_lon, _ = train.intervals()
    if not len(x):
        raise UserError(f"{dataset_dir}: its labelled train samples have no fully observed 1-s interval to fit on")
    t1 = time.perf_counter()
    net, last_loss = fit(x, missing, y_lat, y_lon, settings)
    fit_s = time.perf_counter() - t1
    heldout = score(net, held, thresholds)
    train_acc = score(net, train, thresholds)["model"]
    trained = {**chosen, "train_intervals": len(x), "seed": settings.seed, "steps": settings.steps,
               "batch": settings.batch, "lr": settings.lr, "last_loss": round(last_loss, 5)}
    save(out_dir, net, settings, trained)
    result = {"heldout": heldout, "train": {h: train_acc[h]["accuracy"] for h, _ in HEADS}, "trained": trained,
              "seconds": round(time.perf_counter() - t0, 2), "load_seconds": round(t1 - t0, 2),
              "fit_seconds": round(fit_s, 2)}
    write_json(out_dir / ACCURACY_FILE, result)
    return result


def report_lines(result: dict, out_dir: Path) -> list[str]:
    """The table ``labeler train`` prints: held-out agreement per head and class, model beside rule."""
    t, h = result["trained"], result["heldout"]
    lines = [f"trained on {t['train_samples']} {Path(t['dataset']).name} train samples ({t['train_intervals']} "
             f"intervals) in {result['fit_seconds']:.1f} s ({result['seconds']:.1f} s in all); held out: "
             f"{t['heldout_samples']} {t['heldout_from']} samples ({h['intervals']} intervals)",
             "agreement with the expert labels on the held-out intervals (%):",
             f"  {'head':<13}{'class':<19}{'n':>6}{'model':>8}{'rule':>8}"]
    for head, classes in HEADS:
        m, r = h["model"][head], h["rule"][head]
        rows = [("(all)", m["n"], m["accuracy"], r["accuracy"])]
        rows += [(c, m["per_class"][c]["n"], m["per_class"][c]["accuracy"], r["per_class"][c]["accuracy"])
                 for c in classes if c in m["per_class"]]
        lines += [f"  {head:<13}{c:<19}{n:>6}{_pct(a):>8}{_pct(b):>8}" for c, n, a, b in rows]
    lines.append(f"wrote {out_dir / WEIGHTS_FILE}, {CONFIG_FILE}, {ACCURACY_FILE}")
    return lines


def _pct(v) -> str:
    return "—" if v is None else f"{v:.1f}"
