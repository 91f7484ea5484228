"""`llavida bench ...`: the shared Typer sub-app that benchmark commands join.

Another command module adds a benchmark with ``add_bench_command("latency", fn)`` from its ``register(app)``;
the sub-app is built once per process (:func:`bench_app`) and joined to the CLI here.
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
    app.add_typer(bench_app(), name="bench")
