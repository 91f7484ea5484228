"""A third-party command plugin (a test package, not shipped): ``llavida hello [--name NAME]``.

Registered with ``LLAVIDA_PLUGIN_MODULES=hello_command`` (and ``tests/`` on ``PYTHONPATH``). Its command reads the
registry the way a built-in command does (``get_registry(ctx)``).
"""

import typer

from llavida_core.cli import get_registry
from llavida_core.hookspecs import hookimpl


def hello(ctx: typer.Context, name: str = typer.Option("world", "--name", help="Whom to greet.")):
    """Greet NAME and name the registered rewards."""
    typer.echo(f"hello {name}; rewards: {', '.join(get_registry(ctx).names('reward'))}")


@hookimpl
def register_commands(cli):
    cli.command("hello")(hello)
