"""Validation of the files users write (participants, protocols, and every later file format): one strict
pydantic base and one way of turning its errors into messages that name the file, the field and the rule.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any, TypeVar

from pydantic import AfterValidator, BaseModel, ConfigDict, ValidationError

__all__ = ["StrictModel", "format_validation_errors", "validated", "read_toml"]

_M = TypeVar("_M", bound=BaseModel)


_LEADING_FIELD = re.compile(r"^`([A-Za-z_][\w.]*)` ")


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
        loc = ".".join(str(p) for p in e["loc"])
        msg = e["msg"]
        got = "" if e["type"] == "missing" else f" (got {e.get('input')!r})"
        if e["type"] == "extra_forbidden":
            msg = f"unknown key (not part of the {kind} format)"
        elif e["type"] == "missing":
            msg = "missing required field"
        elif e["type"] == "value_error" and isinstance(e.get("input"), (dict, list)):
            got = ""  # a check across a table's fields: its message has the values that matter
            field = _LEADING_FIELD.match(str(e.get("ctx", {}).get("error", "")))
            if field:  # "`name` must ...": the message is about that field of the table
                loc = f"{loc}.{field.group(1)}" if loc else field.group(1)
                msg = str(e["ctx"]["error"])[field.end() :]
        msg = msg.removeprefix("Value error, ")
        lines.append(f"  field `{loc or '(top level)'}`: {msg}{got}")
    return f"invalid {kind} file {source}:\n" + "\n".join(lines)


def validated(schema: type[_M], data: Any, kind: str, source: str, error: type[Exception]) -> _M:
    """``schema.model_validate(data)``, its errors raised as one ``error`` naming the file and every field.

    Parameters
    ----------
    schema : type of StrictModel
        The file's schema.
    data : Any
        The parsed file.
    kind : str
        What the file is ("participant", "protocol", ...).
    source : str
        Where it came from.
    error : type of Exception
        The error to raise (the file kind's own :class:`~fesmpc.errors.InputError`).
    """
    try:
        return schema.model_validate(data)
    except ValidationError as err:
        raise error(format_validation_errors(kind, source, err)) from None


def read_toml(path: Path, kind: str, error: type[Exception]) -> dict[str, Any]:
    """The parsed TOML file at ``path``; a missing, unreadable or malformed file is one ``error`` naming it.

    Parameters
    ----------
    path : Path
        The file.
    kind : str
        What it is ("participant", "rig", ...), for the messages.
    error : type of Exception
        The error to raise.
    """
    if not path.is_file():
        raise error(f"{kind} file {path} does not exist")
    try:
        text = path.read_text()
    except UnicodeDecodeError as err:
        raise error(f"{kind} file {path} is not valid TOML: {err}") from None
    except OSError as err:
        raise error(f"cannot read {kind} file {path}: {err.strerror}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise error(f"{kind} file {path} is not valid TOML: {err}") from None


def plausible(lo: float, hi: float, unit: str, why: str, *, low_open: bool = False) -> AfterValidator:
    """The check of a float field that accepts only a physically plausible value: within ``[lo, hi]`` (``(lo, hi]``
    with ``low_open``), finite, the range and its reason stated in the error.

    Parameters
    ----------
    lo, hi : float
        The range's ends, in the field's unit.
    unit : str
        The unit, for the message ("" for none).
    why : str
        What the range stands for ("what surface stimulators deliver"), for the message.
    low_open : bool
        Whether ``lo`` itself is excluded.

    Returns
    -------
    pydantic.AfterValidator
        The check, for a field annotated ``Annotated[float, plausible(...)]``.
    """
    rng = f"{'(' if low_open else '['}{lo:g}, {hi:g}]" + (f" {unit}" if unit else "")

    def check(v: float) -> float:
        if not (lo < v if low_open else lo <= v) or not v <= hi:
            raise ValueError(f"must be in {rng} ({why})")
        return v

    return AfterValidator(check)
