"""Validation of the files users write (participants, protocols, and every later file format): one strict
pydantic base and one way of turning its errors into messages that name the file, the field and the rule.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, ValidationError

__all__ = ["StrictModel", "format_validation_errors"]


class StrictModel(BaseModel):
    """Base of every file schema: unknown keys are errors, no type coercion (``"1"`` is not a number), and
    the parsed section is immutable."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


def format_validation_errors(kind: str, source: str, err: ValidationError) -> str:
    """A message listing every invalid field of a file, one line each.

    Parameters
    ----------
    kind : str
        What the file is, for the message ("participant", "protocol", ...).
    source : str
        The file's path (or a description of where the data came from).
    err : pydantic.ValidationError
        The errors pydantic found.

    Returns
    -------
    str
        ``invalid {kind} file {source}:`` followed by lines ``field `a.b`: what is wrong (got value)``.
    """
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = f"unknown key (not part of the {kind} format)"
        elif e["type"] == "missing":
            msg = "missing required field"
        got = "" if e["type"] == "missing" else f" (got {e.get('input')!r})"
        lines.append(f"  field `{loc}`: {msg}{got}")
    return f"invalid {kind} file {source}:\n" + "\n".join(lines)
