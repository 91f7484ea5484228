"""The Typer app, built by a factory from a plugin manager (never at import time).

Each command group lives in its own module under :mod:`llavida_core.commands` exposing
``register(app)``. Errors of the user (:class:`UserError`) print one line and exit 2.
"""

from __future__ import annotations

import importlib
import sys
from dataclasses import dataclass, field

import typer

from llavida_core.errors import UserError

COMMAND_MODULES = (
    "llavida_core.commands.plugins_cmd",
    "llavida_core.commands.backbones_cmd",
    "llavida_core.commands.data_cmd",
    "llavida_core.commands.evaluate_cmd",
    "llavida_core.commands.bench_cmd",
    "llavida_core.commands.train_cmd",
    "llavida_core.commands.experiments_cmd",
    "llavida_core.commands.perception_cmd",
    "llavida_core.commands.synth_cmd",
    "llavida_core.commands.predict_cmd",
    "llavida_core.commands.bench_inference_cmd",
    "llavida_core.commands.config_cmd",
    "llavida_core.commands.labeler_cmd",
)


@dataclass
class AppState:
    disabled: list[str] = field(default_factory=list)
    trace: bool = False
    _registry: object = None

    @property
    def registry(self):
        if self._registry is None:
            from llavida_core.plugins import load_registry

            self._registry = load_registry(disabled=self.disabled, trace=self.trace or None)
        return self._registry


def get_registry(ctx: typer.Context):
    """The registry of the running CLI (loaded on first use)."""
    root = ctx.find_root()
    if not isinstance(root.obj, AppState):
        root.obj = AppState()
    return root.obj.registry


def version_text() -> str:
    """``llavida X.Y.Z`` (the installed distribution's version) and the Python it runs on."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        number = version("llavida")
    except PackageNotFoundError:  # a checkout on sys.path, not installed
        number = "unknown (not installed)"
    return f"llavida {number} (Python {sys.version.split()[0]})"


def _print_version(value: bool) -> None:
    if value:
        typer.echo(version_text())
        raise typer.Exit()


def make_app(registry=None) -> typer.Typer:
    """Build the CLI. ``registry`` (a :class:`llavida_core.plugins.Registry`) is for tests."""
    app = typer.Typer(name="llavida", no_args_is_help=True, add_completion=False,
                      help="Vision-language models as trajectory planners (LLaViDA).",
                      pretty_exceptions_enable=False)

    @app.callback()
    def _root(ctx: typer.Context,
              disable_plugin: list[str] = typer.Option([], "--disable-plugin", help="Do not load this plugin (repeatable)."),
              trace_plugins: bool = typer.Option(False, "--trace-plugins", help="Trace every hook call to stderr."),
              version: bool = typer.Option(False, "--version", is_eager=True, callback=_print_version,
                                           help="Print llavida's version and exit.")):
        ctx.obj = AppState(disabled=list(disable_plugin), trace=trace_plugins, _registry=registry)

    for module in COMMAND_MODULES:
        importlib.import_module(module).register(app)
    return app


def main(argv: list[str] | None = None) -> None:
    """Console entry point: usage errors are click's (exit 2); a UserError is one line, exit 2."""
    try:
        make_app()(args=argv)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(err.exit_code)


if __name__ == "__main__":
    main()
