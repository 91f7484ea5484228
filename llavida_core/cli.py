"""The Typer app, built by a factory from a plugin manager (never at import time).

Every command comes from a plugin's ``register_commands(cli)`` hook: the built-in ones from the core plugin
(``plugins/builtin``), whose command modules under :mod:`llavida_core.commands` each expose ``register(app)``.
Errors of the user (:class:`UserError`) print one line and exit 2.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field

import typer
from typer.models import DefaultPlaceholder

from llavida_core.errors import UserError


@dataclass
class AppState:
    disabled: list[str] = field(default_factory=list)
    trace: bool = False
    _registry: object = None
    _pm: object = None  # the plugin manager the commands came from, when built with these switches

    @property
    def registry(self):
        if self._registry is None:
            from llavida_core.plugins import load_registry, registry_of

            self._registry = registry_of(self._pm) if self._pm is not None else \
                load_registry(disabled=self.disabled, trace=self.trace or None)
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


def make_app(registry=None, *, disabled: list[str] | tuple = (), trace: bool = False) -> typer.Typer:
    """Build the CLI: the commands of the plugins that ``disabled`` (``--disable-plugin``) and the environment
    leave on. ``registry`` (a :class:`llavida_core.plugins.Registry`, for tests): its plugins' commands, and
    the registry the commands use."""
    from llavida_core.plugins import add_commands, make_plugin_manager, plugin_environment

    app = typer.Typer(name="llavida", no_args_is_help=True, add_completion=False,
                      help="Vision-language models as trajectory planners (LLaViDA).",
                      pretty_exceptions_enable=False)

    @app.callback()
    def _root(ctx: typer.Context,
              disable_plugin: list[str] = typer.Option([], "--disable-plugin", help="Do not load this plugin (repeatable)."),
              trace_plugins: bool = typer.Option(False, "--trace-plugins", help="Trace every hook call to stderr."),
              version: bool = typer.Option(False, "--version", is_eager=True, callback=_print_version,
                                           help="Print llavida's version and exit.")):
        # the switches as main read them and the same environment: the commands' manager serves the registry
        same = list(disable_plugin) == list(disabled) and trace_plugins == trace and plugin_environment() == built
        ctx.obj = AppState(disabled=list(disable_plugin), trace=trace_plugins, _registry=registry,
                           _pm=pm if same and registry is None else None)

    pm = registry.pm if registry is not None else make_plugin_manager(disabled=disabled, trace=trace or None)
    built = plugin_environment()
    add_commands(pm, app, command_names)
    return app


def command_names(app: typer.Typer) -> list[str]:
    """The names of ``app``'s commands and groups so far, as ``llavida --help`` lists them."""
    def value(x):
        return x.value if isinstance(x, DefaultPlaceholder) else x

    names = [value(c.name) or typer.main.get_command_name(c.callback.__name__) for c in app.registered_commands]
    names += [value(g.name) or value(g.typer_instance.info.name) for g in app.registered_groups]
    return [n for n in names if n]


def root_switches(argv: list[str]) -> tuple[list[str], bool]:
    """``(--disable-plugin names, --trace-plugins)`` of the words before the command: the app's commands come
    from the plugins, so the switches must be known before click parses the line (click still parses them)."""
    disabled, trace, words = [], False, list(argv)
    while words and words[0].startswith("-") and words[0] != "--":
        word = words.pop(0)
        if word == "--disable-plugin" and words:
            disabled.append(words.pop(0))
        elif word.startswith("--disable-plugin="):
            disabled.append(word.partition("=")[2])
        elif word == "--trace-plugins":
            trace = True
    return disabled, trace


def main(argv: list[str] | None = None) -> None:
    """Console entry point: usage errors are click's (exit 2); a UserError is one line, exit 2."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        disabled, trace = root_switches(argv)
        make_app(disabled=disabled, trace=trace)(args=argv)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(err.exit_code)


if __name__ == "__main__":
    main()
