"""An exclusive lock on a file: two processes building the same acados solver wait for each other."""

from __future__ import annotations

from pathlib import Path
from types import TracebackType
from typing import IO

__all__ = ["FileLock"]


class FileLock:
    """An exclusive ``flock`` on ``path``, held within a ``with`` block (the file is created if need be).

    Parameters
    ----------
    path : Path
        The lock file (its folder is created on entry).
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fh: IO[str] | None = None

    def __enter__(self) -> FileLock:
        """Wait for the lock and take it.

        Returns
        -------
        FileLock
            This lock.
        """
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "w")  # closed in __exit__
        fcntl.flock(self._fh, fcntl.LOCK_EX)
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        """Release the lock and close the file.

        Parameters
        ----------
        exc_type, exc, tb
            The exception leaving the block, if any (not suppressed).
        """
        import fcntl

        assert self._fh is not None
        fcntl.flock(self._fh, fcntl.LOCK_UN)
        self._fh.close()
        self._fh = None
