"""The options of a plugin object (perception provider, reward, labeler): a pydantic class the kind's ABC
declares as ``options``, validated once by the registry, so a bad option is one line naming the plugin and
the field before any work."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, ValidationError

from llavida_core.errors import UserError


class NoOptions(BaseModel):
    """The options of a plugin that takes none."""

    model_config = ConfigDict(extra="forbid")


def validate_options(model: type[BaseModel], options: dict | BaseModel | None, label: str,
                     base: BaseModel | None = None) -> BaseModel:
    """``options`` validated by ``model`` on top of ``base`` (the settings already given, else the defaults);
    a bad one is a one-line UserError that starts with ``label`` (e.g. ``rewards: collision``)."""
    if isinstance(options, model):
        return options
    given = dict(options or {})
    try:
        return model.model_validate({**(base.model_dump() if base is not None else {}), **given})
    except ValidationError as err:
        raise UserError(f"{label} {_problem(model, err)}") from None


def _problem(model: type[BaseModel], err: ValidationError) -> str:
    errors = err.errors()
    unknown = sorted(str(e["loc"][0]) for e in errors if e["type"] == "extra_forbidden" and e["loc"])
    if unknown and not model.model_fields:
        return f"takes no options, got {', '.join(unknown)}"
    if unknown:
        return f"has no option {unknown[0]!r} (known: {', '.join(model.model_fields)})"
    first = errors[0]
    key = ".".join(map(str, first["loc"])) or "options"
    error = (first.get("ctx") or {}).get("error")
    what = str(error) if first["type"] == "value_error" and error is not None else first["msg"]
    return f"option {key}: {what}"
