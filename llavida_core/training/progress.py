"""The Trainer's terminal output in ``llavida train``: one bar per training stage, its logs as numbers.

transformers' ``ProgressCallback`` printed each log as ``{'loss': '7.269', ...}`` (the numbers formatted as
strings) on stdout, which a redirected run buffered to the end; :class:`StageProgress` writes one line per log
on stderr instead, ``[sft] step 50/2000 {"loss": 7.269, "grad_norm": 2.118, ...}`` (JSON, numbers as numbers),
above its bar.
"""

from __future__ import annotations

import json
import sys

from transformers import TrainerCallback
from transformers.trainer_callback import PrinterCallback, ProgressCallback

from llavida_core.console import number


def log_line(stage: str, step: int, max_steps: int, logs: dict) -> str:
    values = {k: number(v) for k, v in logs.items() if k != "total_flos"}
    return f"[{stage}] step {step}/{max_steps} {json.dumps(values)}"


class StageProgress(TrainerCallback):
    """A bar over the stage's optimizer steps (``disable_tqdm`` hides the bar, never the log lines)."""

    def __init__(self, stage: str):
        self.stage = stage
        self.bar = None

    def on_train_begin(self, args, state, control, **kwargs):
        from tqdm.auto import tqdm

        if state.is_world_process_zero:
            self.bar = tqdm(total=state.max_steps, initial=state.global_step, desc=self.stage, unit="step",
                            dynamic_ncols=True, disable=bool(args.disable_tqdm), file=sys.stderr)

    def on_step_end(self, args, state, control, **kwargs):
        if self.bar is not None:
            self.bar.update(state.global_step - self.bar.n)

    def on_log(self, args, state, control, logs=None, **kwargs):
        if not state.is_world_process_zero or not logs:
            return
        line = log_line(self.stage, state.global_step, state.max_steps, logs)
        if self.bar is not None:
            self.bar.write(line, file=sys.stderr)
        else:
            print(line, file=sys.stderr, flush=True)

    def on_train_end(self, args, state, control, **kwargs):
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def use_stage_progress(trainer, stage: str) -> None:
    """Replace the Trainer's own progress / printer callback by :class:`StageProgress`."""
    trainer.remove_callback(ProgressCallback)
    trainer.remove_callback(PrinterCallback)
    trainer.add_callback(StageProgress(stage))
