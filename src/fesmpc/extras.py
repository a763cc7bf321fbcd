"""The optional parts of fesmpc and the packages they need (``pip install "fesmpc[EXTRA]"``).

A simulation needs none of them. Code that needs one imports it through :func:`require`, so that a missing
package is an error naming the extra to install, not an ``ImportError`` from deep inside a driver.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from .errors import FesmpcError

__all__ = ["EXTRAS", "MissingExtraError", "require"]

#: Each extra and what it is for (the packages are listed in ``pyproject.toml``).
EXTRAS: dict[str, str] = {
    "hardware": "stimulators (RehaStim 2, P24), serial encoders, LSL streams and NI-DAQmx sensors",
    "monitor": "the live monitor (fesmpc run --monitor, fesmpc monitor --replay)",
    "study": "population studies (rows in Parquet, local processes or a Dask cluster)",
    "bench": "the IPOPT reference solver of the benchmark and the tests",
}


class MissingExtraError(FesmpcError, ImportError):
    """A package of an optional part of fesmpc is not installed; the message names the extra to install."""


def require(module: str, extra: str, what: str) -> ModuleType:
    """Import ``module``, or raise :class:`MissingExtraError` naming the extra that installs it.

    Parameters
    ----------
    module : str
        The module to import (e.g. ``"serial"``, ``"websockets"``).
    extra : str
        The extra of fesmpc that installs it (one of :data:`EXTRAS`).
    what : str
        What needs it, for the message (e.g. ``"the RehaStim 2 driver"``).

    Returns
    -------
    module
        The imported module.
    """
    if extra not in EXTRAS:
        raise ValueError(f"unknown extra {extra!r}; one of {', '.join(EXTRAS)}")
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise MissingExtraError(
            f"{what} needs the optional package {module.split('.')[0]!r} ({EXTRAS[extra]}): "
            f'pip install "fesmpc[{extra}]" (or "fesmpc[lab]" for every part of the lab); {err}'
        ) from err
