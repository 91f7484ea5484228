"""``--report DIR``: a markdown report in the paper's Table 1 layout, per-step tables, and PNG plots.

Plots: ``horizons.png`` (L2 and collision per horizon, both protocols), ``worst_bev.png`` (the worst samples
by mean L2 in BEV: GT red, prediction green, occupancy of all six steps grey) and, given the dataset,
``worst_front.png`` (the same trajectories drawn on the front camera image through its calibration).
"""

from __future__ import annotations

import html
import re
import sys
import unicodedata
from pathlib import Path

import numpy as np

from llavida_core.errors import UserError
from llavida_core.evaluation.groundtruth import GroundTruth
from llavida_core.evaluation.metrics import CELL0_CENTRE, GRID, HORIZONS, N_STEPS, PROTOCOLS, RESOLUTION
from llavida_core.geometry import quat_to_rotmat
from llavida_core.io import atomic_open, write_text

PROTOCOL_TITLES = {"stp3": "ST-P3", "uniad": "UniAD"}

# The BEV frame is LIDAR_TOP. Records carry camera calibrations only, so without a record field ``lidar``
# ({sensor2ego_translation, sensor2ego_rotation}) the nominal nuScenes LIDAR_TOP mounting is used: 0.986 m
# ahead of the ego origin, 1.840 m above the ground, rotated -90 deg about z (lidar +y = ego +x). BEV
# points are drawn on the ground plane (ego z = 0), i.e. 1.84 m below the sensor.
NOMINAL_LIDAR_TO_EGO = {"sensor2ego_translation": [0.985793, 0.0, 1.84019],
                        "sensor2ego_rotation": [0.7071067811865476, 0.0, 0.0, -0.7071067811865476]}


def _fmt(v) -> str:
    return "—" if v is None else f"{v:.2f}"


_MD_PUNCT = re.compile(r"([\\`*_\[\]|~#!$])")


def _one_line(text) -> str:
    """``text`` with every control, format and separator character (newlines included) as a plain space."""
    return "".join(" " if c != " " and unicodedata.category(c)[0] in "CZ" else c for c in str(text))


def md_text(text) -> str:
    """``text`` as literal inline markdown (a table cell, a name): no cell or line break, no markup, no HTML."""
    return html.escape(_MD_PUNCT.sub(r"\\\1", _one_line(text).strip()), quote=False)  # "** a **" is no bold


def md_code(text) -> str:
    """``text`` as one inline code span, whatever backticks it holds (a fence longer than any run in it)."""
    text = _one_line(text)
    fence = "`" * (1 + max((len(r) for r in re.findall("`+", text)), default=0))
    return f"{fence} {text} {fence}" if "`" in text else f"{fence}{text}{fence}"


def plot_label(text) -> str:
    """``text`` for a matplotlib label: ``$`` would start mathtext (and a bad formula fails the plot)."""
    return _one_line(text).replace("$", r"\$")


def _row(name: str, out: dict, protocol: str) -> str:
    block = out.get(protocol)
    cells = [name] + [(_fmt(block[metric][h]) if block else "—")
                      for metric in ("l2", "collision") for h in (*HORIZONS, "avg")]
    return "| " + " | ".join(cells) + " |"


def _protocol_tables(out: dict, compare: dict, name: str, protocols, sub: str) -> list[str]:
    """One Table 1 style table per protocol: the model's row first, then the compared rows."""
    lines = []
    head = ["Method"] + [f"{m} {h}" for m in ("L2 (m)", "Col. (%)") for h in (*HORIZONS, "Avg")]
    for p in protocols:
        lines += [f"{sub} {PROTOCOL_TITLES[p]} protocol", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head),
                  _row(f"**{md_text(name)}**", out, p)]
        lines += [_row(md_text(other), o, p) for other, o in (compare or {}).items()]
        lines.append("")
    return lines


def _per_step_table(out: dict, name: str, protocols, sub: str) -> list[str]:
    """One per-step table: L2 is the same under both protocols, the collision tests are not."""
    blocks = {p: out[p] for p in protocols if out.get(p)}
    if not blocks:
        return []
    first = next(iter(blocks.values()))
    cols = [f"{PROTOCOL_TITLES[p]} box col. (%) | {PROTOCOL_TITLES[p]} point col. (%)" for p in blocks]
    notes = "; ".join(f"{PROTOCOL_TITLES[p]}: {b['num_samples']} samples, {b['gt_collision_samples']} whose GT box "
                      f"collides at some step (those steps not counted), occupancy `{b['occupancy']}`"
                      for p, b in blocks.items())
    lines = [f"{sub} {md_text(name)}: per step", "", notes + ".", "",
             "| step | t (s) | L2 (m) | " + " | ".join(cols) + " |", "|---|---|---|" + "---|---|" * len(blocks)]
    for t in range(N_STEPS):
        cells = [f"{100 * b['per_step']['box_collision'][t]:.3f} | {100 * b['per_step']['point_collision'][t]:.3f}"
                 for b in blocks.values()]
        lines.append(f"| {t} | {0.5 * (t + 1):.1f} | {first['per_step']['l2'][t]:.4f} | " + " | ".join(cells) + " |")
    return lines + [""]


def _meta_table(meta: dict, name: str, sub: str) -> list[str]:
    lines = [f"{sub} {md_text(name)}: meta-action accuracy (%)", "", f"Samples: {meta['num_samples']}.", "",
             "| type | per-interval 1s | 2s | 3s | cumulative 1s | 2s | 3s |", "|---|---|---|---|---|---|---|"]
    for axis in ("lateral", "longitudinal"):
        a = meta[axis]
        cells = [f"{a['per_interval'][h]:.1f}" for h in HORIZONS] + [f"{a['cumulative'][h]:.1f}" for h in HORIZONS]
        lines.append(f"| {axis} | " + " | ".join(cells) + " |")
    return lines + [""]


def markdown(out: dict, compare: dict[str, dict] | None = None, title: str = "Planning evaluation",
             name: str = "model", evaluation=None, level: int = 1, tables: bool = True) -> str:
    """The report text. ``compare``: other OUT dicts (e.g. baselines) shown as extra rows of each protocol's
    table. ``level``: the title's heading level (2 when the report is a section of a larger document);
    ``tables``: False leaves out the protocol tables (the larger document has them)."""
    protocols = [p for p in PROTOCOLS if p in out or any(p in o for o in (compare or {}).values())]
    h, sub = "#" * level, "#" * (level + 1)
    lines = [f"{h} {title}", ""]
    if tables:
        lines += ["Per-horizon and averaged L2 (m) and collision rate (%) (the paper's Table 1).", ""]
        lines += _protocol_tables(out, compare, name, protocols, sub)
    lines += _per_step_table(out, name, protocols, sub)
    if out.get("meta_action"):
        lines += _meta_table(out["meta_action"], name, sub)
    cov = out["coverage"]
    lines += [f"{sub} {md_text(name)}: coverage", "",
              (f"Complete: {'yes' if cov['complete'] else '**no** — scores cover only the usable predictions'}; "
               f"missing: {cov['missing']}; unparsed: {cov['unparsed']}; prediction tokens not in the GT "
               f"(ignored): {cov['extra_tokens']}."), ""]
    if evaluation is not None and evaluation.unparsed_reasons:
        lines += ["| unparsed token | reason |", "|---|---|"]
        for token, reason in list(evaluation.unparsed_reasons.items())[:50]:
            lines.append(f"| {md_text(token)} | {md_text(reason)} |")
        lines.append("")
    return "\n".join(lines)


# ---------------------------------------------------------------- plots
def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_png(fig, path: Path) -> None:
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=110, metadata={"Software": None})


def plot_horizons(out: dict, path: Path, compare: dict[str, dict] | None = None, name: str = "model") -> None:
    """L2 (top) and collision (bottom) per horizon, one column per protocol, one bar per method."""
    plt = pyplot()
    runs = {name: out, **(compare or {})}
    protocols = [p for p in PROTOCOLS if p in out or any(p in o for o in runs.values())]
    fig, axes = plt.subplots(2, len(protocols), figsize=(5.2 * len(protocols), 6.4), squeeze=False)
    x = np.arange(len(HORIZONS))
    width = 0.8 / max(1, len(runs))
    for col, p in enumerate(protocols):
        for row, (metric, ylabel) in enumerate((("l2", "L2 (m)"), ("collision", "collision (%)"))):
            ax = axes[row][col]
            for k, (run, o) in enumerate(runs.items()):
                if o.get(p):
                    ax.bar(x + (k - (len(runs) - 1) / 2) * width, [o[p][metric][h] for h in HORIZONS], width,
                           label=plot_label(run))
            ax.set_xticks(x, HORIZONS)
            ax.set_ylabel(ylabel)
            ax.set_ylim(bottom=0)
            ax.grid(axis="y", alpha=0.3)
            if row == 0:
                ax.set_title(f"{PROTOCOL_TITLES[p]} protocol")
            else:
                ax.set_xlabel("horizon")
    axes[0][0].legend(fontsize=8)
    fig.suptitle("L2 and collision per horizon")
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)


def _occupancy_union_uniad(gt: GroundTruth, i: int) -> np.ndarray | None:
    """Union of the six steps in the UniAD layout (rows forward, columns right)."""
    if "uniad" in gt.occ:
        return gt.dense_maps("uniad", i).any(axis=0)
    if "stp3" in gt.occ:
        return gt.dense_maps("stp3", i).any(axis=0)[::-1]
    return None


def worst_samples(evaluation, k: int = 4) -> list[int]:
    """Positions (into ``evaluation.gt_index``) of the ``k`` samples with the largest mean L2."""
    per = next(iter(evaluation.per_sample.values()))
    score = per["l2"].mean(axis=1)
    return [int(j) for j in np.argsort(-score, kind="stable")[:k]]


def plot_worst_bev(evaluation, gt: GroundTruth, path: Path, k: int = 4, name: str = "prediction") -> list[int]:
    plt = pyplot()
    picks = worst_samples(evaluation, k)
    fig, axes = plt.subplots(1, len(picks), figsize=(3.6 * len(picks), 4.2), squeeze=False)
    edge = CELL0_CENTRE - RESOLUTION / 2
    for ax, j in zip(axes[0], picks):
        i = int(evaluation.gt_index[j])
        occ = _occupancy_union_uniad(gt, i)
        if occ is not None:
            ax.imshow(occ, cmap="Greys", vmin=0, vmax=2, origin="lower", interpolation="nearest",
                      extent=(edge, edge + GRID * RESOLUTION, edge, edge + GRID * RESOLUTION))
        g, p = np.asarray(gt.traj[i], float), evaluation.pred[j]
        valid = np.asarray(gt.traj_mask[i]).all(axis=-1) > 0
        ax.plot(np.r_[0, p[:, 0]], np.r_[0, p[:, 1]], "o-", color="green", ms=3, label=plot_label(name), zorder=2)
        ax.plot(np.r_[0, g[valid, 0]], np.r_[0, g[valid, 1]], "o-", color="red", ms=3, label="GT", zorder=3)
        ax.add_patch(plt.Rectangle((-0.925, -1.542), 1.85, 4.084, fill=False, color="black", lw=0.8))
        pts = np.vstack([g[valid], p, [[0.0, 0.0]]])
        lo, hi = pts.min(axis=0) - 8.0, pts.max(axis=0) + 8.0
        half = max(hi - lo) / 2
        mid = (lo + hi) / 2
        ax.set_xlim(mid[0] - half, mid[0] + half)
        ax.set_ylim(mid[1] - half, mid[1] + half)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m, right)")
        ax.set_ylabel("y (m, forward)")
        l2 = evaluation.per_sample[next(iter(evaluation.per_sample))]["l2"][j].mean()
        ax.set_title(f"{gt.tokens[i]}\nmean L2 {l2:.2f} m", fontsize=7)
    axes[0][0].legend(fontsize=8, loc="lower right")
    fig.suptitle(f"{plot_label(name)}: worst samples by mean L2 (BEV; grey: occupancy of the six future steps)")
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)
    return picks


# ---------------------------------------------------------------- camera projection
def project_bev_to_image(points_bev, camera: dict, lidar: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (K, 2) of BEV ground points and whether each lies in front of the camera.

    BEV (LIDAR_TOP, x right, y forward) -> ego via the lidar mounting, at ground height (ego z = 0) ->
    camera via the inverse of ``sensor2ego`` -> pixels via ``intrinsics``.
    """
    lidar = lidar or NOMINAL_LIDAR_TO_EGO
    pts = np.asarray(points_bev, dtype=np.float64).reshape(-1, 2)
    r_l = quat_to_rotmat(lidar["sensor2ego_rotation"])
    t_l = np.asarray(lidar["sensor2ego_translation"], dtype=np.float64)
    lidar_pts = np.column_stack([pts, np.full(len(pts), -t_l[2])])  # the ground, below the sensor
    ego = lidar_pts @ r_l.T + t_l
    ego[:, 2] = 0.0
    r_c = quat_to_rotmat(camera["sensor2ego_rotation"])
    t_c = np.asarray(camera["sensor2ego_translation"], dtype=np.float64)
    cam = (ego - t_c) @ r_c  # = R_c^T (p - t)
    k = np.asarray(camera["intrinsics"], dtype=np.float64).reshape(3, 3)
    front = cam[:, 2] > 0.5
    uvw = cam @ k.T
    uv = uvw[:, :2] / np.where(np.abs(uvw[:, 2:3]) < 1e-9, 1e-9, uvw[:, 2:3])
    return uv, front


def _dataset_records(dataset: Path, split: str, tokens: set[str]) -> dict[str, dict]:
    from llavida_core.data.dataset import read_records

    return {r.get("sample_token"): r for r in read_records(dataset, split) if r.get("sample_token") in tokens}


def plot_worst_front(evaluation, gt: GroundTruth, picks: list[int], dataset, split: str, path: Path,
                     name: str = "prediction") -> str | None:
    """Draw GT and prediction on CAM_FRONT; returns a note when it cannot (no image, no calibration)."""
    from llavida_core.guard import is_inside
    from llavida_core.images import load_rgb
    from llavida_core.io import read_json

    dataset = Path(dataset)
    meta_path = dataset / "metadata.json"
    dataroot = Path(read_json(meta_path, "dataset metadata").get("dataroot", dataset)) if meta_path.is_file() \
        else dataset
    tokens = {gt.tokens[int(evaluation.gt_index[j])] for j in picks}
    try:
        records = _dataset_records(dataset, split, tokens)
    except UserError as err:
        return f"no camera view: {err}"
    plt = pyplot()
    drawn = []
    for j in picks:
        token = gt.tokens[int(evaluation.gt_index[j])]
        cam = (records.get(token) or {}).get("cameras", {}).get("CAM_FRONT")
        if not cam or not is_inside(dataroot, cam.get("path")) or not (dataroot / cam["path"]).is_file():
            continue  # a path outside the dataroot (a tampered dataset) is never opened
        try:
            img = np.asarray(load_rgb(dataroot / cam["path"]))
        except UserError:
            continue  # a damaged image is left out of the plot
        drawn.append((j, token, cam, records[token].get("lidar"), img))
    if not drawn:
        return f"no CAM_FRONT image found for the worst samples under {dataroot}"
    fig, axes = plt.subplots(1, len(drawn), figsize=(5 * len(drawn), 3.4), squeeze=False)
    for ax, (j, token, cam, lidar, img) in zip(axes[0], drawn):
        i = int(evaluation.gt_index[j])
        ax.imshow(img)
        valid = np.asarray(gt.traj_mask[i]).all(axis=-1) > 0
        for pts, color, z in ((evaluation.pred[j], "green", 2), (np.asarray(gt.traj[i], float)[valid], "red", 3)):
            uv, front = project_bev_to_image(pts, cam, lidar)  # GT drawn last: above the prediction
            ax.plot(uv[front, 0], uv[front, 1], "o-", color=color, ms=3, zorder=z)
        ax.set_xlim(0, img.shape[1])
        ax.set_ylim(img.shape[0], 0)
        ax.set_title(f"{token}\n(GT red, {plot_label(name)} green)", fontsize=7)
        ax.axis("off")
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)
    return None


def write_report(out: dict, report_dir, evaluation=None, gt: GroundTruth | None = None, dataset=None,
                 split: str = "val", compare: dict[str, dict] | None = None, name: str = "model",
                 worst: int = 4, level: int = 1, title: str = "Planning evaluation", tables: bool = True) -> list[Path]:
    """Write ``report.md`` and the plots into ``report_dir``; returns the files written.

    The BEV and camera views need ``evaluation`` (from :func:`run_evaluation`) and ``gt``. ``level`` and
    ``title``: the report's heading (``llavida train`` makes it a section of its own report).
    """
    report_dir = Path(report_dir)
    report_dir.mkdir(parents=True, exist_ok=True)
    written = [report_dir / "horizons.png"]
    plot_horizons(out, written[0], compare, name)
    notes = []
    figures = ["![L2 and collision per horizon, one column per protocol](horizons.png)"]
    if evaluation is not None and gt is not None and len(evaluation.gt_index):
        picks = plot_worst_bev(evaluation, gt, report_dir / "worst_bev.png", k=worst, name=name)
        written.append(report_dir / "worst_bev.png")
        figures.append(f"![{md_text(name)}: worst samples, BEV](worst_bev.png)")
        if dataset is not None:
            note = plot_worst_front(evaluation, gt, picks, dataset, split, report_dir / "worst_front.png", name=name)
            if note:
                notes.append(note)
                print(f"warning: {note}", file=sys.stderr)
            else:
                written.append(report_dir / "worst_front.png")
                figures.append(f"![{md_text(name)}: worst samples, front camera](worst_front.png)")
    text = markdown(out, compare, title=title, name=name, evaluation=evaluation, level=level, tables=tables)
    text += f"\n{'#' * (level + 1)} Figures\n\n" + "\n\n".join(figures) + "\n"
    if notes:
        text += "\n" + "\n".join(f"Note: {n}" for n in notes) + "\n"
    write_text(report_dir / "report.md", text)
    written.append(report_dir / "report.md")
    return written
