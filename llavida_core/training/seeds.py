"""``--seeds 0,1,2``: one run directory per seed under the output (``OUT/seed-<k>``), each resumable, the
synthetic data made once and shared, then ``OUT/seeds_report.{json,md}``: every row's mean with its
hierarchical interval and each comparison's verdict with seed noise counted."""

from __future__ import annotations

import os
from pathlib import Path

from llavida_core.errors import UserError

MAX_SEEDS = 32


def parse_seeds(text: str | None) -> list[int] | None:
    """``"0,1,2"`` -> [0, 1, 2]; empty, repeated, negative, out-of-range or non-integer seeds: one line."""
    if text is None:
        return None
    from llavida_core.config import MAX_SEED

    items = [t.strip() for t in text.split(",")]
    if not any(items):
        raise UserError("--seeds: give at least one seed, e.g. --seeds 0,1,2")
    seeds = []
    for item in items:
        try:
            value = int(item)
        except ValueError:
            raise UserError(f"--seeds: {item!r} is not an integer seed") from None
        if not 0 <= value <= MAX_SEED:
            raise UserError(f"--seeds: {value} is outside 0..{MAX_SEED}")
        if value in seeds:
            raise UserError(f"--seeds: seed {value} is given twice")
        seeds.append(value)
    if len(seeds) > MAX_SEEDS:
        raise UserError(f"--seeds: at most {MAX_SEEDS} seeds, got {len(seeds)}")
    return seeds


def seed_dir(output: Path, seed: int) -> Path:
    return Path(output) / f"seed-{seed}"


def share_synthetic(first: Path, other: Path) -> None:
    """Hard-link the first seed's finished synthetic data into another seed's run directory (the data does
    not depend on the run's seed: ``data.synthetic.seed`` makes it). Files are never rewritten in place
    (every write is atomic), so a link is as safe as a copy; across file systems it is a copy."""
    import shutil

    from llavida_core.paths import refuse_symlink, remove_own_tree
    from llavida_core.training.pipeline import MARKER, SYNTHETIC_DIR

    src, dst = first / SYNTHETIC_DIR, other / SYNTHETIC_DIR
    if not (src / MARKER).is_file() or dst.exists() or dst.is_symlink():
        return  # a RUN/synthetic already there is the run's own business (the build stage checks it)
    partial = other / ".partial" / f"{SYNTHETIC_DIR}-shared"
    refuse_symlink(partial.parent, "partial folder")
    remove_own_tree(partial, "half-made shared synthetic folder")  # our own, from a killed run
    partial.parent.mkdir(parents=True, exist_ok=True)
    try:
        shutil.copytree(src, partial, copy_function=os.link)
    except OSError:
        remove_own_tree(partial, "half-made shared synthetic folder")
        shutil.copytree(src, partial)
    partial.rename(dst)


def run_seeds(output: Path, cfg, registry, names: list[str], seeds: list[int]) -> dict:
    """Each seed's recipe in ``OUT/seed-<k>``, then the summary (when the eval stage ran)."""
    from llavida_core.evaluation.seeds import markdown, summary
    from llavida_core.io import write_json, write_text
    from llavida_core.training.eval_stage import TITLES, comparison_pairs
    from llavida_core.training.stages import run_recipe

    dirs = [seed_dir(output, s) for s in seeds]
    for k, (seed, run_dir) in enumerate(zip(seeds, dirs)):
        if k and cfg.data.dataroot is None:
            run_dir.mkdir(parents=True, exist_ok=True)
            share_synthetic(dirs[0], run_dir)
        run_recipe(run_dir, cfg.model_copy(update={"seed": seed}), registry, names)
    if "eval" not in names:
        return {}
    result = summary(dirs, comparison_pairs(["sft", "tpo", "grpo"]), TITLES)
    write_json(Path(output) / "seeds_report.json", result)
    write_text(Path(output) / "seeds_report.md", markdown(result, TITLES))
    print(f"seeds report: {Path(output) / 'seeds_report.md'}")
    return result
