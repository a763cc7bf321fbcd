"""The errors fesmpc raises on purpose.

Every check of an input (a file, a setting, an argument, a path) raises an :class:`InputError` (a
``ValueError``) or a subclass, with a message that names the field and the allowed range. The command line
turns exactly these into a one-line message and exit code 2; anything else is a bug and crashes with its
traceback.
"""

from __future__ import annotations

__all__ = ["FesmpcError", "InputError", "PathExistsError", "PathNotFoundError"]


class FesmpcError(Exception):
    """Base of the errors fesmpc raises on purpose (bad input, a rig that cannot be reached)."""


class InputError(FesmpcError, ValueError):
    """An input is invalid: a value out of range, a malformed file, an impossible setting."""


class PathExistsError(InputError, FileExistsError):
    """A file that fesmpc would create exists already (nothing is overwritten silently)."""


class PathNotFoundError(InputError, FileNotFoundError):
    """A file the user named does not exist."""
