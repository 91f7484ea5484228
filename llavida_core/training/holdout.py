"""Train scenes the SFT stage leaves for the RL stages' prompts (``sft.rl_holdout_scenes``, not the paper's).

With ``N > 0`` a seeded choice of N train scenes is kept out of SFT, and TPO / GRPO draw their prompts from
those scenes only, so the reference model's answers on them are not ones it was fitted to. ``0`` (the paper,
the default): SFT trains on every train scene and the RL stages draw from all of them.
"""

from __future__ import annotations

import numpy as np

from llavida_core.errors import UserError


def holdout_scenes(samples, n: int, seed: int) -> list[str]:
    """The N scene names (sorted) held out of SFT: a choice seeded by the run's seed, so both stages agree."""
    if n == 0:
        return []
    names = sorted({s.record["scene_name"] for s in samples})
    if n >= len(names):
        raise UserError(f"sft.rl_holdout_scenes: {n} would leave SFT no scene (the train split has {len(names)})")
    rng = np.random.default_rng([seed, 27])
    return sorted(names[i] for i in rng.choice(len(names), size=n, replace=False))


def split_train(samples, n: int, seed: int) -> tuple[list, list, list[str]]:
    """``(sft_samples, rl_samples, held_out_scene_names)``; with ``n == 0`` both sample lists are all of them."""
    held = set(holdout_scenes(samples, n, seed))
    if not held:
        return samples, samples, []
    sft = [s for s in samples if s.record["scene_name"] not in held]
    rl = [s for s in samples if s.record["scene_name"] in held]
    return sft, rl, sorted(held)
