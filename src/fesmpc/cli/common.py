"""What every command group of the command line shares: options built from a configuration's declarations,
JSON output, and the notes the commands print.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from collections.abc import Sequence
from typing import Any, TypeVar

from ..options import options_of

__all__ = ["add_options", "config_from", "dump", "finite", "report_compilation", "quiet_device_libraries", "say"]

_C = TypeVar("_C")


def add_options(
    parser: argparse.ArgumentParser,
    config: type[Any],
    names: Sequence[str] | None = None,
    *,
    positional: Sequence[str] = (),
) -> list[str]:
    """Add one argparse option per declared field of ``config`` (its flag, type, choices, default and its one
    help text), and return the field names added.

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The command's parser.
    config : dataclass type
        A configuration whose fields are made with :func:`~fesmpc.options.option`.
    names : sequence of str, optional
        Only these fields (default: every one the command line offers).
    positional : sequence of str
        Fields given as positional arguments (e.g. ``run``'s protocol).
    """
    added = []
    for f, opt in options_of(config):
        if not opt.cli or (names is not None and f.name not in names):
            continue
        rule, default = opt.rule, f.default
        shown = "" if default is None or default is False or rule.kind == "flag" else f" (default {default})"
        if f.name in positional:
            parser.add_argument(f.name, help=opt.help)
        elif rule.kind == "flag":
            parser.add_argument(_flag(f.name), dest=f.name, action="store_true", help=opt.help)
        else:
            kind = {"choice": str, "int": int, "float": float, "text": str}[rule.kind]
            parser.add_argument(
                _flag(f.name),
                dest=f.name,
                type=kind,
                default=default,
                choices=rule.choices or None,
                metavar=opt.metavar,
                help=opt.help + shown,
            )
        added.append(f.name)
    return added


def _flag(name: str) -> str:
    return "--" + name.lower().replace("_", "-")


def config_from(args: argparse.Namespace, config: type[_C], names: Sequence[str], **fixed: Any) -> _C:
    """The configuration the parsed ``args`` give for the fields ``names`` (others at their defaults).

    Parameters
    ----------
    args : argparse.Namespace
        The parsed command line.
    config : dataclass type
        The configuration.
    names : sequence of str
        The fields the command line gave (from :func:`add_options`).
    **fixed : Any
        Fields the command sets itself (``fixed``: name = value).
    """
    return config(**{n: getattr(args, n) for n in names}, **fixed)


def finite(obj: Any) -> Any:
    """``obj`` with every non-finite float as None (JSON has no NaN: a metric over an empty window, e.g. of
    a session that stopped early, is null).

    Parameters
    ----------
    obj : Any
        Numbers, lists, tuples and dicts of them.
    """
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite(v) for v in obj]
    return obj


def dump(obj: Any) -> str:
    """``obj`` as indented JSON (non-finite numbers as null).

    Parameters
    ----------
    obj : Any
        JSON-ready data.
    """
    return json.dumps(finite(obj), indent=2, allow_nan=False)


def say(command: str, line: str) -> None:
    """A note of ``fesmpc COMMAND`` on standard error.

    Parameters
    ----------
    command : str
        The command's name.
    line : str
        The note.
    """
    print(f"fesmpc {command}: {line}", file=sys.stderr)


def report_compilation() -> None:
    """Tell the user when kernels were compiled in this run (the first after install) rather than loaded."""
    from ..kernel_cache import compiled_this_run

    names = compiled_this_run()
    if names:
        print(
            f"note: compiled {len(names)} numba kernel(s) on this first run; they are cached on disk, "
            "so later runs start fast",
            file=sys.stderr,
        )


def quiet_device_libraries() -> None:
    """science_mode_4 logs every call at INFO on stderr (a line per keep-alive): warnings only."""
    logging.getLogger("science_mode_4").setLevel(logging.WARNING)
