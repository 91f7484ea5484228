"""User-facing errors: the CLI prints them as one line and exits 2."""


class UserError(Exception):
    """Bad input from the user (a file, a field, a name). Printed without a traceback."""

    exit_code = 2


class PluginError(UserError):
    """A plugin could not be registered (duplicate name, bad object)."""


def brief_repr(obj, limit: int = 80) -> str:
    """A repr cut to one short line (what a plugin returned or registered may be anything, of any size)."""
    import reprlib

    text = " ".join(reprlib.repr(obj).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def error_summary(err: BaseException) -> str:
    """``Type: first line of the message`` of an exception a plugin raised (one line, bounded)."""
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    return f"{type(err).__name__}: {lines[0][:200]}" if lines else type(err).__name__


def unknown_name(kind: str, name: str, known) -> UserError:
    known = sorted(known)
    return UserError(f"unknown {kind} {name!r}; known: {', '.join(known) if known else '(none registered)'}")
