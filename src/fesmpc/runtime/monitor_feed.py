"""What the session loop sees of the live monitor: :class:`MonitorFeed`, a tap that hands every sample and
event to the monitor's server process through a non-blocking pipe (:mod:`fesmpc.runtime.monitor_frames`) and a
stop source that says when a page pressed STOP. Made by :meth:`fesmpc.runtime.monitor.MonitorServer.begin`, one
per session."""

from __future__ import annotations

import os
import select
import time
from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any

from .monitor_frames import pack_close, pack_event, pack_sample, sample_struct

__all__ = ["MonitorFeed", "STOP_REASON"]

#: The reason a STOP from a page gives the session (its ``stop_reason``: ``emergency stop: ...``).
STOP_REASON = "stopped from the monitor"


class MonitorFeed:
    """What the session loop sees of the monitor: a :class:`~fesmpc.runtime.taps.Tap` and a
    :class:`~fesmpc.runtime.loop.StopSource` (made by :meth:`MonitorServer.begin`, one per session).

    Every method the loop calls returns at once: a sample is one ``write`` of a small frame to a
    non-blocking pipe (dropped and counted in :attr:`dropped_samples` when the pipe is full), the stop
    request and the incidents are set by another thread and only read here.

    Parameters
    ----------
    fd : int
        The write end of the data pipe to the server's process (non-blocking).
    columns : sequence of str
        ``"k"`` and the row fields sent, in order (:data:`COLUMNS`).
    incidents : deque
        The server's incidents for the session's log, ``(kind, detail)`` pairs.
    blocking : bool
        Wait for room in the pipe instead of dropping (a replay, which paces itself; never the live loop).
    stop_reason : str, optional
        A stop requested already (STOP pressed before the session began).
    """

    def __init__(
        self,
        fd: int,
        columns: Sequence[str],
        incidents: deque[tuple[str, str]],
        *,
        blocking: bool = False,
        stop_reason: str | None = None,
    ) -> None:
        self._fd = fd
        self._fields = tuple(columns[1:])
        self._fmt = sample_struct(len(self._fields))
        self.incidents = incidents
        self.blocking = bool(blocking)
        self.dropped_samples = 0
        self.dropped_events = 0
        self.closed = False
        self.broken = False  # the server's process is gone: nothing more is written
        self._stop_reason = stop_reason
        self._reported_drops = 0
        self._drops_reported_at = -1e9

    def _write(self, frame: bytes) -> bool:
        """Whether ``frame`` went into the pipe (whole: it is below PIPE_BUF)."""
        if self.broken:
            return True
        while True:
            try:
                os.write(self._fd, frame)
                return True
            except BlockingIOError:
                if not self.blocking:
                    return False
                select.select([], [self._fd], [], 1.0)
            except OSError:  # the server's process is gone (EPIPE); its reader stops the session
                self.broken = True
                return True

    # ------------------------------------------------------------------ Tap (the loop's thread)
    def sample(self, k: int, row: Mapping[str, float]) -> None:
        """Hand over one recorded sample (dropped and counted if the server's process is behind).

        Parameters
        ----------
        k : int
            Sample index [-].
        row : mapping of str to float
            The sample's TimeSeries fields (SI units).
        """
        if not self._write(pack_sample(self._fmt, k, self.dropped_samples, [row[f] for f in self._fields])):
            self.dropped_samples += 1

    def event(self, event: Mapping[str, Any]) -> None:
        """Hand over one event (dropped and counted if the server's process is behind).

        Parameters
        ----------
        event : mapping
            The event (``k``, ``t``, ``kind``, ``detail``).
        """
        if not self._write(pack_event(dict(event))):
            self.dropped_events += 1

    def close(self) -> None:
        """The session ended (nothing more will be fed)."""
        self.closed = True
        self._write(pack_close())

    # ------------------------------------------------------------------ StopSource (the loop's thread)
    def stop_requested(self) -> str | None:
        """``"stopped from the monitor"`` once a page pressed STOP (or the reason the monitor failed), else
        None."""
        return self._stop_reason

    def drain_events(self) -> Sequence[tuple[str, str]]:
        """The monitor's incidents since the last call (refused connections, dropped messages, STOP, and at
        most once a second how many samples the monitor missed)."""
        if self.dropped_samples != self._reported_drops:
            now = time.monotonic()
            if now - self._drops_reported_at >= 1.0:
                self.incidents.append(
                    (
                        "monitor_behind",
                        f"{self.dropped_samples - self._reported_drops} "
                        "sample(s) not handed to the monitor (its process was behind); the "
                        "session is unaffected",
                    )
                )
                self._reported_drops, self._drops_reported_at = self.dropped_samples, now
        q = self.incidents
        if not q:
            return ()
        out = []
        while True:
            try:
                out.append(q.popleft())
            except IndexError:
                return out

    def request_stop(self, reason: str = STOP_REASON) -> None:
        """Ask the loop to stop (from the monitor's reader thread; the first reason is kept).

        Parameters
        ----------
        reason : str
            What the log will say.
        """
        if self._stop_reason is None:
            self._stop_reason = reason
