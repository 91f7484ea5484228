"""A BEV figure of the samples whose plans touch the road boundary most, the map drawn under the plan and GT
(``RUN/eval/worst_ccr_<stage>.png``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from llavida_core.evaluation import pdms

N_PANELS = 6
VIEW_M = 30.0  # half-width of each panel around the plan


def worst_samples(curb: np.ndarray, l2: np.ndarray, k: int = N_PANELS) -> np.ndarray:
    """Indices of the ``k`` samples with the most boundary-hit steps (ties: larger L2 first)."""
    hits = np.asarray(curb).sum(axis=1)
    order = np.lexsort((-np.asarray(l2), -hits))
    return order[: min(k, int((hits > 0).sum()))]


def _draw_map(ax, boundary: np.ndarray, drivable: list) -> None:
    from matplotlib.patches import PathPatch
    from matplotlib.path import Path as MplPath

    for exterior, holes in drivable:
        rings = [np.asarray(exterior), *[np.asarray(h) for h in holes]]
        codes = np.concatenate([[MplPath.MOVETO] + [MplPath.LINETO] * (len(r) - 2) + [MplPath.CLOSEPOLY]
                                for r in rings])
        ax.add_patch(PathPatch(MplPath(np.concatenate(rings), codes), facecolor="0.88", edgecolor="none", zorder=0))
    for line in boundary:
        ax.plot(line[:, 0], line[:, 1], color="0.25", lw=1.2, zorder=1)


def _draw_boxes(ax, traj: np.ndarray, color: str, zorder: int) -> None:
    for quad in pdms.box_corners(traj):
        ax.fill(quad[:, 0], quad[:, 1], facecolor="none", edgecolor=color, lw=0.6, alpha=0.6, zorder=zorder)


def plot_worst_ccr(path: Path, stage_title: str, tokens: list[str], pred: np.ndarray, gt: np.ndarray,
                   curb: np.ndarray, boundary: list, drivable: list) -> bool:
    """Write the figure; False (nothing written) when no plan touches the boundary."""
    from llavida_core.evaluation.report import pyplot, save_png

    l2 = np.linalg.norm(pred - gt, axis=-1).mean(axis=1)
    picks = worst_samples(curb, l2)
    if not len(picks):
        return False
    plt = pyplot()
    cols = min(3, len(picks))
    rows = (len(picks) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.6 * rows), squeeze=False)
    for ax in axes.ravel()[len(picks):]:
        ax.axis("off")
    for ax, i in zip(axes.ravel(), picks):
        _draw_map(ax, boundary[i], drivable[i])
        _draw_boxes(ax, pred[i], "tab:red", 2)
        ax.plot(pred[i][:, 0], pred[i][:, 1], "-o", color="tab:red", ms=3, label=stage_title, zorder=3)
        ax.plot(gt[i][:, 0], gt[i][:, 1], "-s", color="tab:green", ms=3, label="GT", zorder=4)  # GT above
        centre = np.concatenate([pred[i], gt[i]]).mean(axis=0)
        ax.set_xlim(centre[0] - VIEW_M, centre[0] + VIEW_M)
        ax.set_ylim(centre[1] - VIEW_M, centre[1] + VIEW_M)
        ax.set_aspect("equal")
        ax.set_title(f"{tokens[i]}\n{int(curb[i].sum())} of 6 steps on the boundary", fontsize=7)
        ax.tick_params(labelsize=6)
    axes.ravel()[0].legend(fontsize=7, loc="lower left")
    fig.suptitle(f"{stage_title}: plans touching the road boundary most (BEV, x right, y forward, metres)",
                 fontsize=9)
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)
    return True
