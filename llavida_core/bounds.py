"""Bounds of the numeric options, shared by the run config's schema and the CLI's flags.

Every numeric config field has a lower and an upper bound (``tests/test_guard_bounds.py`` walks the schema):
beyond them a value makes no sense (a negative count, a zero pixel budget, a seed numpy refuses) or costs
without limit (10⁹ new tokens, a batch of 10⁹), and it is refused with the config, before anything is written.
"""

from __future__ import annotations

from llavida_core.errors import UserError

MAX_SEED = 2**32 - 1  # numpy's legacy seeding (transformers' set_seed calls np.random.seed) takes 0 .. 2**32 - 1
MAX_NEW_TOKENS = 32768  # tokens one answer may be decoded to (the paper's answers are ~1 000)
MAX_BATCH = 4096  # samples in one forward (per device), prompts per sampling call
MAX_GLOBAL_BATCH = 65536
MAX_STEPS = 10**8  # optimizer steps, and the step counts of checkpoints and logs
MAX_SAMPLES = 10**7  # samples or prompts a stage or a command may be capped at (nuScenes has ~34 000)
MAX_GROUP = 1024  # answers sampled per prompt (TPO's k, GRPO's group size, `bench sampling --k`)
MAX_REPEATS = 1000  # timed runs of a benchmark
MAX_SCENES = 1000  # synthetic scenes (v1.0-trainval names 850)
MAX_LR = 1.0
MAX_TOKENS = 2**20  # a sequence length in tokens (a filter, not an allocation)


def check_range(value, flag: str, low, high) -> None:
    """A CLI flag's value within ``low .. high`` (inclusive), else a one-line UserError naming the flag."""
    if isinstance(value, bool) or not low <= value <= high:
        raise UserError(f"{flag} must be in {low}..{high}, got {value}")
