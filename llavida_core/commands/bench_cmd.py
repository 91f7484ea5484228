"""`llavida bench ...`: the shared Typer sub-app that benchmark commands join.

``register(app)`` adds the built-in benchmarks (their functions live beside the commands they time) and joins
the sub-app to the CLI; a plugin's ``register_commands`` may add one with ``add_bench_command("name", fn)``.
The sub-app is built once per process (:func:`bench_app`).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import cache

import typer


@cache
def bench_app() -> typer.Typer:
    """The ``bench`` sub-app (one per process; commands are resolved when the CLI runs)."""
    return typer.Typer(help="Benchmarks (timings as JSON).", no_args_is_help=True)


def add_bench_command(name: str, fn: Callable, **kwargs) -> None:
    """Add ``fn`` as ``llavida bench NAME``; adding the same name again is a no-op (make_app may run twice)."""
    app = bench_app()
    if any(info.name == name for info in app.registered_commands):
        return
    app.command(name, **kwargs)(fn)


def register(app: typer.Typer) -> None:
    from llavida_core.commands import bench_inference_cmd, evaluate_cmd

    add_bench_command("evaluator", evaluate_cmd.bench_evaluator_command)
    add_bench_command("latency", bench_inference_cmd.latency_command)
    add_bench_command("sampling", bench_inference_cmd.sampling_command)
    add_bench_command("answer-tokens", bench_inference_cmd.answer_tokens_command)
    app.add_typer(bench_app(), name="bench")
