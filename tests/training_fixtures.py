"""Helpers of the training tests (kept out of the package: nothing in llavida uses them)."""

from __future__ import annotations

from transformers import TrainerCallback


class StopAfterSteps(TrainerCallback):
    """Stops training after ``n`` optimizer steps (tests simulate a killed run with it)."""

    def __init__(self, n: int, exc: type[BaseException] = KeyboardInterrupt):
        self.n, self.exc = n, exc

    def on_save(self, args, state, control, **kwargs):
        if state.global_step >= self.n:
            raise self.exc(f"stopped after step {state.global_step}")
