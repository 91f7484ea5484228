"""``RUN/eval/training_curves.png``: the logged loss of SFT (with its span losses), TPO's loss and reward
margin, GRPO's reward, one panel per stage that trained (LLaMA-Factory's ``plot_loss`` habit). Read from each
stage's ``train_summary.json`` ``log``."""

from __future__ import annotations

from pathlib import Path

from llavida_core.io import read_json

# stage -> [(logged key, label)] drawn in that stage's panel; the first is the main curve
PANELS = {
    "sft": [("loss", "loss"), ("loss_trajectory", "trajectory span"), ("loss_meta_action", "meta-action span"),
            ("loss_other", "reasoning / other")],
    "tpo": [("loss", "DPO loss"), ("margin", "reward margin"), ("reward_accuracy", "reward accuracy")],
    "grpo": [("reward", "reward"), ("loss", "loss"), ("reward_std", "reward std (groups)")],
}
TITLES = {"sft": "SFT", "tpo": "TPO", "grpo": "GRPO"}


def stage_logs(run_dir: Path) -> dict[str, list[dict]]:
    """stage -> its logged steps (entries with a ``step`` and at least one number), for stages that trained."""
    out = {}
    for stage in PANELS:
        path = Path(run_dir) / stage / "train_summary.json"
        if not path.is_file():
            continue
        log = read_json(path, f"{stage} train summary").get("log") or []
        rows = [r for r in log if isinstance(r, dict) and isinstance(r.get("step"), int)
                and any(isinstance(r.get(k), (int, float)) for k, _ in PANELS[stage])]
        if rows:
            out[stage] = rows
    return out


def plot_training_curves(run_dir: Path, path: Path) -> bool:
    """Write the figure; False (nothing written) when no stage logged a step."""
    from llavida_core.evaluation.report import pyplot, save_png

    logs = stage_logs(run_dir)
    if not logs:
        return False
    plt = pyplot()
    fig, axes = plt.subplots(1, len(logs), figsize=(4.6 * len(logs), 3.6), squeeze=False)
    for ax, (stage, rows) in zip(axes[0], logs.items()):
        twin = None
        for k, (key, label) in enumerate(PANELS[stage]):
            pts = [(r["step"], r[key]) for r in rows if isinstance(r.get(key), (int, float))]
            if not pts:
                continue
            steps, values = zip(*pts)
            if stage != "sft" and k > 0:  # margins and rewards have their own scale
                twin = twin or ax.twinx()
                twin.plot(steps, values, "--", lw=1, label=label)
                twin.set_ylabel(", ".join(lbl for _, lbl in PANELS[stage][1:]), fontsize=7)
            else:
                ax.plot(steps, values, lw=1.4 if k == 0 else 0.9, label=label)
        ax.set_title(f"{TITLES[stage]} ({len(rows)} logged steps)", fontsize=9)
        ax.set_xlabel("optimizer step")
        ax.grid(alpha=0.3)
        handles, labels = ax.get_legend_handles_labels()
        if twin is not None:
            h2, l2 = twin.get_legend_handles_labels()
            handles, labels = handles + h2, labels + l2
        ax.legend(handles, labels, fontsize=7)
    fig.suptitle("Training curves (logged steps of each stage's train_summary.json)", fontsize=9)
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)
    return True
