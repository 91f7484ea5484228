"""The stage runner of ``llavida train``: build -> sft -> pairs -> tpo (or grpo) -> eval, resumable.

Each stage works in ``RUN/.partial/<dir>/`` (kept across a crash, so SFT resumes from its Trainer
checkpoints there) and, on success, writes a ``COMPLETE`` marker into it and renames it to
``RUN/<dir>/``. A stage whose ``RUN/<dir>/COMPLETE`` exists is skipped; a final directory therefore only
ever holds a finished stage, and one without the marker is not llavida's: refused before any stage runs,
never removed. ``RUN/config.yaml`` holds the resolved config; rerunning a run directory with
another config is an error naming the first differing key.

Several processes (torchrun / accelerate launch): every rank runs every stage function; a stage that is
not distributed runs on rank 0 while the others wait, and only rank 0 renames and writes markers.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from llavida_core.config import DEFAULT_STAGES, STAGES, RunConfig, dump_yaml, read_run_config
from llavida_core.errors import UserError
from llavida_core.io import read_json, write_json, write_text
from llavida_core.paths import refuse_symlink

if TYPE_CHECKING:  # stages.py imports this module
    from llavida_core.training.stages import Runtime

STAGE_DIRS = {"build": "dataset", "sft": "sft", "pairs": "pairs", "tpo": "tpo", "grpo": "grpo", "eval": "eval"}
# Config sections each stage's output depends on (recorded in its marker).
STAGE_INPUTS = {
    "build": ("data", "seed", "eval.perception", "eval.perception_options", "eval.split"),
    "sft": ("data", "seed", "backbone", "preset", "model", "backbone_options", "sft"),
    "pairs": ("data", "seed", "backbone", "preset", "model", "backbone_options", "sft", "tpo"),
    "tpo": ("data", "seed", "backbone", "preset", "model", "backbone_options", "sft", "tpo"),
    "grpo": ("data", "seed", "backbone", "preset", "model", "backbone_options", "sft", "grpo", "rewards"),
    "eval": ("data", "seed", "backbone", "preset", "model", "backbone_options", "sft", "tpo", "eval"),
}
# Inputs added after runs were made: in the digest only when set (not at their defaults), so the markers of
# existing runs stay valid.
LATER_INPUTS = {"pairs": ("rewards",), "tpo": ("rewards",), "eval": ("grpo", "rewards")}
# What each stage reads from earlier ones: every tuple needs one of its stages complete or among those to run.
NEEDS = {"sft": (("build",),), "pairs": (("build",), ("sft",)), "tpo": (("build",), ("sft",), ("pairs",)),
         "grpo": (("build",), ("sft",)), "eval": (("build",),)}  # eval without a model stage: the baselines
MARKER = "COMPLETE"
SYNTHETIC_DIR = "synthetic"  # RUN/synthetic: the synthetic dataroot the build stage makes without --dataroot
# Keys that change how a run is watched, not what it computes: a rerun may change them.
WATCH_ONLY = (("sft", "report_to"), ("tpo", "report_to"), ("grpo", "report_to"))


def semantic(data: dict) -> dict:
    """The config dict without the :data:`WATCH_ONLY` keys."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    for section, key in WATCH_ONLY:
        if isinstance(out.get(section), dict):
            out[section].pop(key, None)
    return out


def rank() -> int:
    return int(os.environ.get("RANK", "0"))


def world() -> int:
    return int(os.environ.get("WORLD_SIZE", "1"))


def is_main() -> bool:
    return rank() == 0


def barrier() -> None:
    if world() > 1:
        from accelerate import PartialState

        PartialState().wait_for_everyone()


def gather_merge(part: list) -> list:
    """Each process's list (its items set, the others ``None``) merged into the full list on every process."""
    if world() == 1:
        return part
    import torch.distributed as dist

    parts: list = [None] * world()
    dist.all_gather_object(parts, part)
    return [next((p[i] for p in parts if p[i] is not None), None) for i in range(len(part))]


def parse_stages(text: str | None) -> list[str]:
    if text is None:
        return list(DEFAULT_STAGES)
    names = [s.strip() for s in text.split(",") if s.strip()]
    if not names:  # `--stages ""` used to run the default stages, `--stages ,` none at all
        raise UserError(f"--stages: give at least one stage of {', '.join(STAGES)}")
    bad = [s for s in names if s not in STAGES]
    if bad:
        raise UserError(f"--stages: unknown stage {bad[0]!r}; known: {', '.join(STAGES)}")
    return [s for s in STAGES if s in names]  # always in pipeline order


def _without_defaults(data, defaults):
    """``data`` minus the fields equal to ``defaults`` (recursively): a key added later at its default value
    leaves the digests of existing stages unchanged."""
    if not isinstance(data, dict) or not isinstance(defaults, dict):
        return data
    return {k: _without_defaults(v, defaults.get(k)) for k, v in data.items()
            if k not in defaults or v != defaults[k]}


def config_digest(config: RunConfig, stage: str, *, version: int = 2) -> str:
    """The digest of what ``stage`` reads from the config. ``version=1``: as version 1 wrote it (the data
    options flat), so the stage markers of run directories made then stay valid."""
    data, defaults = semantic(config.to_dict()), RunConfig().to_dict()
    if version == 1:
        from llavida_core.data.options import flatten_v1

        for d in (data, defaults):
            d["data"] = {**d["data"], "options": flatten_v1(d["data"]["options"])}
    data = _without_defaults(data, defaults)
    part = {}
    later = LATER_INPUTS.get(stage, ())
    for key in (*STAGE_INPUTS[stage], *later):  # "a.b" picks one field of a section
        value = data
        for name in key.split("."):
            value = value.get(name) if isinstance(value, dict) else None
        if value is not None or key not in later:
            part[key] = value
    return hashlib.sha256(json.dumps(part, sort_keys=True).encode()).hexdigest()[:16]


def check_replaceable(path: Path) -> None:
    """``path`` is absent or a finished llavida stage (its marker): a folder without one is not llavida's."""
    if (path.exists() or path.is_symlink()) and not (path / MARKER).is_file():
        raise UserError(f"{path} exists and is not a finished llavida stage (no {MARKER} marker); move it away "
                        f"or use another --output (llavida removes only what it wrote)")


def first_difference(a: Any, b: Any, path: str = "") -> str | None:
    if isinstance(a, dict) and isinstance(b, dict):
        for key in list(a) + [k for k in b if k not in a]:
            d = first_difference(a.get(key), b.get(key), f"{path}.{key}" if path else key)
            if d:
                return d
        return None
    return None if a == b else (path or "(top level)")


@dataclass
class Context:
    """What a stage function gets: the run, its config, where to write, and what the stages share."""

    run_dir: Path
    config: RunConfig
    work: Path = Path()  # this stage's partial directory (write here)
    runtime: Runtime | None = None  # shared between the stages of one invocation (stages.make_pipeline sets it)

    def final(self, stage: str) -> Path:
        return self.run_dir / STAGE_DIRS[stage]

    def complete(self, stage: str) -> bool:
        return (self.final(stage) / MARKER).is_file()


StageFn = Callable[[Context], None]


class Pipeline:
    def __init__(self, run_dir, config: RunConfig, stages: dict[str, StageFn], *,
                 distributed: tuple[str, ...] = ("sft", "pairs", "tpo", "grpo")):
        self.ctx = Context(Path(run_dir), config)
        self.stages = stages
        self.distributed = distributed

    def write_config(self) -> None:
        path = self.ctx.run_dir / "config.yaml"
        if path.is_file():
            old = semantic(read_run_config(path).to_dict())
            diff = first_difference(old, semantic(self.ctx.config.to_dict()))
            if diff:
                raise UserError(f"{path}: this run was made with another config (first difference: {diff}); "
                                f"use a new --output")
            return
        if is_main():
            write_text(path, dump_yaml(self.ctx.config))

    def run(self, names: list[str], *, log: Callable[[str], None] = print) -> dict[str, str]:
        """Run the named stages in order; returns ``{stage: "done"|"skipped"}``. The main process holds
        ``RUN/.lock`` meanwhile: a second ``llavida train`` on the same run directory is refused."""
        from contextlib import nullcontext

        from llavida_core.io import exclusive_lock

        if self.ctx.run_dir.exists() and not self.ctx.run_dir.is_dir():
            raise UserError(f"--output {self.ctx.run_dir} is a file, not a run directory")
        self.check_prerequisites(names)
        self.ctx.run_dir.mkdir(parents=True, exist_ok=True)
        lock = exclusive_lock(self.ctx.run_dir / ".lock", f"run directory {self.ctx.run_dir}") if is_main() \
            else nullcontext()
        with lock:
            return self._run(names, log)

    def check_prerequisites(self, names: list[str]) -> None:
        """Before anything is written: each stage to run finds what it reads (:data:`NEEDS`) complete in the run
        directory or among ``names`` (``--stages eval`` into an empty directory failed inside eval, leaving
        ``config.yaml`` and ``.partial/`` behind)."""
        have = {n for n in STAGES if n in names or self.ctx.complete(n)}
        for name in names:
            missing = [] if self.ctx.complete(name) else [o for o in self._needs(name) if not have & set(o)]
            if missing:
                needs = " and ".join(o[0] if len(o) == 1 else f"one of {'/'.join(o)}" for o in missing)
                raise UserError(f"--stages {','.join(names)}: the {name} stage needs {needs} (not complete in "
                                f"{self.ctx.run_dir}, not among the stages to run); e.g. --stages "
                                f"{','.join(self._with_needs(names, have))}")

    def _needs(self, stage: str) -> list[tuple[str, ...]]:
        """:data:`NEEDS` of ``stage`` among the stages this pipeline has (a build-only one needs nothing)."""
        return [o for o in NEEDS.get(stage, ()) if set(o) & set(self.stages)]

    def _with_needs(self, names: list[str], have: set[str]) -> list[str]:
        """``names`` plus, transitively, the first stage of every need nothing satisfies (pipeline order)."""
        wanted, todo = set(names), list(names)
        while todo:
            stage = todo.pop()
            if self.ctx.complete(stage):
                continue
            for opts in self._needs(stage):
                if not (have | wanted) & set(opts):
                    wanted.add(opts[0])
                    todo.append(opts[0])
        return [s for s in STAGES if s in wanted]

    def check_dirs(self, names: list[str]) -> None:
        """Before any work: the folders the stages to run will create are absent or finished llavida stages
        (a user's ``RUN/dataset/`` is never replaced), and ``.partial`` is no symlink planted there."""
        todo = [n for n in names if not self.ctx.complete(n)]
        partial = self.ctx.run_dir / ".partial"
        for path in (partial, *(partial / STAGE_DIRS[n] for n in todo)):
            refuse_symlink(path, "partial stage folder")
        dirs = [STAGE_DIRS[n] for n in todo]
        if "build" in todo and self.ctx.config.data.dataroot is None:
            dirs.append(SYNTHETIC_DIR)
        for d in dirs:
            check_replaceable(self.ctx.run_dir / d)

    def _run(self, names: list[str], log: Callable[[str], None]) -> dict[str, str]:
        self.check_dirs(names)
        self.write_config()
        barrier()
        status = {}
        for name in names:
            if self.ctx.complete(name):
                marker = read_json(self.ctx.final(name) / MARKER, "stage marker")
                digests = (config_digest(self.ctx.config, name), config_digest(self.ctx.config, name, version=1))
                if not isinstance(marker, dict) or marker.get("config") not in digests:
                    raise UserError(f"{self.ctx.final(name)}: made with another config; use a new --output")
                log(f"[{name}] complete, skipped ({self.ctx.final(name)})")
                status[name] = "skipped"
                continue
            work = self.ctx.run_dir / ".partial" / STAGE_DIRS[name]
            if is_main():
                work.mkdir(parents=True, exist_ok=True)
            barrier()
            self.ctx.work = work
            log(f"[{name}] running in {work}")
            if name in self.distributed or is_main():
                self.stages[name](self.ctx)
            barrier()
            if is_main():
                self.finish(name, work)
            barrier()
            status[name] = "done"
            log(f"[{name}] done -> {self.ctx.final(name)}")
        return status

    def finish(self, name: str, work: Path) -> None:
        write_json(work / MARKER, {"stage": name, "config": config_digest(self.ctx.config, name)})
        final = self.ctx.final(name)
        if final.exists() or final.is_symlink():  # appeared while the stage ran: never replaced
            raise UserError(f"{final} appeared while the {name} stage ran; move it away and rerun (the stage's "
                            f"output is kept in {work})")
        os.replace(work, final)
        try:
            (self.ctx.run_dir / ".partial").rmdir()
        except OSError:
            pass
