"""Silencing acados' C code: its SQP prints to the process's standard output, whatever its print level."""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
from collections.abc import Iterator

__all__ = ["c_stdout_silenced"]


@contextlib.contextmanager
def c_stdout_silenced() -> Iterator[None]:
    """Send the process's file descriptor 1 to /dev/null meanwhile.

    acados' SQP prints "maximum iterations reached" from C at every step that stops at its limit (mode
    ``"sqp2"``), whatever its print level. Python's and C's buffers are flushed on entry and exit, so what was
    printed before and after still appears.

    Yields
    ------
    None
        Within the context, output written to file descriptor 1 is discarded.
    """
    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    libc.fflush(None)
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        libc.fflush(None)
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)
