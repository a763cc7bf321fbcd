"""Options declared once: each field of a configuration dataclass carries its help text and its rule, and the
same declaration validates the value, documents it and builds its command-line option.

A configuration (e.g. :class:`~fesmpc.experiments.config.RunConfig`) is a frozen dataclass whose fields are
made with :func:`option`; its ``__post_init__`` calls :func:`check_options`, which raises an
:class:`~fesmpc.errors.InputError` naming the field, the rule and the value received. The command line
(:mod:`fesmpc.cli`) adds one argparse option per field from the same :class:`Option`: its flag, type, choices,
default and help.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import re
import textwrap
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, TypeVar

from .errors import InputError

__all__ = [
    "Rule",
    "Option",
    "option",
    "options_of",
    "check_options",
    "documented",
    "choice",
    "integer",
    "number",
    "flag",
    "text",
    "optional",
]


@dataclass(frozen=True)
class Rule:
    """What values a field takes.

    Attributes
    ----------
    ok : callable
        ``ok(value)``: whether the value is allowed.
    must : str
        The rule for people, completing "`name` ...": e.g. ``"must be an integer in [1, 1000]"``.
    kind : {"choice", "int", "float", "flag", "text"}
        The value's kind on the command line.
    choices : tuple of str
        The allowed values of a choice (empty otherwise).
    nullable : bool
        Whether None is allowed (the command line's default only: it has no way to type None).
    """

    ok: Callable[[Any], bool]
    must: str
    kind: str
    choices: tuple[str, ...] = ()
    nullable: bool = False


@dataclass(frozen=True)
class Option:
    """One option's declaration: its help text (the one text the command line and the documentation show)
    and its rule.

    Attributes
    ----------
    help : str
        What the option does, with its unit.
    rule : Rule
        Its allowed values.
    cli : bool
        Whether the command line offers it (False for options that only the API can give, such as objects).
    metavar : str or None
        The placeholder of its value in the command line's help.
    """

    help: str
    rule: Rule
    cli: bool = True
    metavar: str | None = None


def option(default: Any, help: str, rule: Rule, *, cli: bool = True, metavar: str | None = None) -> Any:
    """A dataclass field declared with its help text and rule.

    Parameters
    ----------
    default : Any
        The default value (immutable).
    help : str
        What the option does, with its unit.
    rule : Rule
        Its allowed values (from :func:`choice`, :func:`integer`, :func:`number`, :func:`flag`, :func:`text`,
        :func:`optional`).
    cli : bool
        Whether the command line offers it.
    metavar : str, optional
        Placeholder of the value in the command line's help.
    """
    return field(default=default, metadata={"option": Option(help, rule, cli, metavar)})


def options_of(config: Any) -> Iterator[tuple[dataclasses.Field[Any], Option]]:
    """The fields of a configuration class (or instance) declared with :func:`option`, in order.

    Parameters
    ----------
    config : dataclass type or instance
        The configuration.
    """
    for f in dataclasses.fields(config):
        opt = f.metadata.get("option")
        if isinstance(opt, Option):
            yield f, opt


def check_options(config: Any) -> None:
    """Raise :class:`~fesmpc.errors.InputError` for the first field whose value breaks its rule.

    Parameters
    ----------
    config : dataclass instance
        The configuration to check.
    """
    for f, opt in options_of(config):
        value = getattr(config, f.name)
        if not opt.rule.ok(value):
            raise InputError(f"`{f.name}` {opt.rule.must}, got {value!r}")


_T = TypeVar("_T")


def _rst(help: str) -> str:
    """A help text as reST prose: its markup characters escaped (``id-*`` is no emphasis) and its
    command-line options (``--observer``) literals, so that the smart quotes do not make dashes of them."""
    escaped = re.sub(r"([\\*`|])", r"\\\1", help)
    escaped = re.sub(r"(?<=\w)_(?=\W|$)", r"\\_", escaped)  # ``name_`` would be a reference
    return re.sub(r"(?<![\w`-])(--\w[\w-]*)", r"``\1``", escaped)


def documented(cls: type[_T]) -> type[_T]:
    """Append to a configuration class's docstring the numpydoc ``Parameters`` section of its fields, from
    their declarations (so that the help text is written once).

    Each entry is a field's name, its type as written, its default and its help text (a field made with
    :func:`option`) or, for a field that is not an option, the text in its metadata's ``"doc"``.

    Parameters
    ----------
    cls : type
        A dataclass whose fields are made with :func:`option` (or carry ``metadata={"doc": ...}``).

    Raises
    ------
    TypeError
        If a field of the constructor has neither.
    """
    lines = ["", "", "Parameters", "----------"]
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if not f.init:
            continue
        opt = f.metadata.get("option")
        doc = opt.help if isinstance(opt, Option) else f.metadata.get("doc")
        if not isinstance(doc, str):
            raise TypeError(f"{cls.__name__}.{f.name} has no help text (not an option, no metadata 'doc')")
        kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        default = "" if f.default is dataclasses.MISSING else f", default {f.default!r}"
        lines.append(f"{f.name} : {kind}{default}")
        body = _rst(doc) if isinstance(opt, Option) else doc  # a help text is plain; a "doc" is reST
        lines.extend(textwrap.wrap(body, 100, initial_indent="    ", subsequent_indent="    ", break_on_hyphens=False))
    cls.__doc__ = (inspect.cleandoc(cls.__doc__ or "") + "\n".join(lines)).strip() + "\n"
    return cls


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_real(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def choice(*values: str, must: str | None = None) -> Rule:
    """One of ``values``.

    Parameters
    ----------
    *values : str
        The allowed values.
    must : str, optional
        The rule's text (default ``"must be one of a, b, c"``).
    """
    return Rule(lambda v: v in values, must or f"must be one of {', '.join(values)}", "choice", tuple(values))


def integer(lo: int, hi: int | None = None, *, must: str | None = None) -> Rule:
    """An integer (not a bool) in ``[lo, hi]`` (no upper bound where ``hi`` is None).

    Parameters
    ----------
    lo, hi : int
        The bounds, inclusive.
    must : str, optional
        The rule's text (default ``"must be an integer in [lo, hi]"`` or ``">= lo"``).
    """
    text = must or (f"must be an integer in [{lo}, {hi}]" if hi is not None else f"must be an integer >= {lo}")
    return Rule(lambda v: _is_int(v) and lo <= v and (hi is None or v <= hi), text, "int")


def number(lo: float, hi: float = math.inf, *, lo_open: bool = False, hi_open: bool = False, must: str) -> Rule:
    """A finite real number (an integer is one too) between ``lo`` and ``hi``.

    Parameters
    ----------
    lo, hi : float
        The bounds.
    lo_open, hi_open : bool
        Whether a bound itself is excluded.
    must : str
        The rule's text, with the unit (e.g. ``"must be in [0, 20] N m"``).
    """

    def ok(v: Any) -> bool:
        return _is_real(v) and (lo < v if lo_open else lo <= v) and (v < hi if hi_open else v <= hi)

    return Rule(ok, must, "float")


def flag() -> Rule:
    """True or False (a switch on the command line)."""
    return Rule(lambda v: isinstance(v, bool), "must be True or False", "flag")


def text(*, also: Callable[[Any], bool] | None = None, must: str = "must be a non-empty text") -> Rule:
    """A non-empty string (a name or a path), or a value ``also`` accepts.

    Parameters
    ----------
    also : callable, optional
        Whether another value is allowed through the API (e.g. a loaded :class:`~fesmpc.model.Participant`).
    must : str
        The rule's text.
    """
    return Rule(lambda v: (isinstance(v, str) and v != "") or (also is not None and also(v)), must, "text")


def optional(rule: Rule) -> Rule:
    """``rule``, or None.

    Parameters
    ----------
    rule : Rule
        The rule of a value that is given.
    """
    return Rule(lambda v: v is None or rule.ok(v), rule.must, rule.kind, rule.choices, True)
