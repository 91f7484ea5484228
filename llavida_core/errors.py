"""User-facing errors: the CLI prints them as one line and exits 2."""


class UserError(Exception):
    """Bad input from the user (a file, a field, a name). Printed without a traceback."""

    exit_code = 2


class PluginError(UserError):
    """A plugin could not be registered (duplicate name, bad object)."""


def unknown_name(kind: str, name: str, known) -> UserError:
    known = sorted(known)
    return UserError(f"unknown {kind} {name!r}; known: {', '.join(known) if known else '(none registered)'}")
