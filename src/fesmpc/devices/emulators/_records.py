"""What an emulated device received and sent, bounded for long dry runs.

A test reads every frame a driver sent (:class:`ReceivedFrame`) and everything the device answered
(:class:`SentFrame`); an hour-long rehearsal at 100 Hz would keep millions of them. :class:`DeviceRecord` keeps
the newest ``limit`` of each (and of the delivered-current changes) and counts what it forgot, while the
figures that describe the whole run (the longest gap between two valid packets, the last valid arrival, the
frame counts) are kept exactly, whatever was forgotten.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass

__all__ = ["ReceivedFrame", "SentFrame", "DeviceRecord", "RECORD_LIMIT"]

#: Default number of entries a record keeps (per kind): about 15 minutes of a session at 100 Hz, a few tens of
#: MB at most.
RECORD_LIMIT = 200_000


@dataclass(frozen=True)
class ReceivedFrame:
    """One frame the device received.

    Attributes
    ----------
    t_s : float
        Arrival time (monotonic clock) [s].
    raw : bytes
        The frame as received, from start byte to stop byte.
    valid : bool
        Whether its framing, length and checksum are right.
    error : str
        Why not ("crc", "length", "escape", "short", "header"), or "" when valid.
    ignored : bool
        True if the device did not act on it (it was "unplugged": the ``silent`` fault).
    """

    t_s: float
    raw: bytes
    valid: bool
    error: str = ""
    ignored: bool = False


@dataclass(frozen=True)
class SentFrame:
    """Bytes the device sent.

    Attributes
    ----------
    t_s : float
        When they were written (monotonic clock) [s].
    data : bytes
        The bytes (a frame, or line noise for the ``garbled`` fault).
    """

    t_s: float
    data: bytes


class DeviceRecord:
    """The bounded record of one emulated device (not thread-safe: its device's lock guards it).

    Parameters
    ----------
    limit : int
        Entries kept per kind (received frames, sent frames, current changes), >= 2.
    """

    def __init__(self, limit: int = RECORD_LIMIT) -> None:
        if not (isinstance(limit, int) and limit >= 2):
            raise ValueError(f"`limit` must be an integer >= 2, got {limit!r}")
        self.limit = limit
        self.frames: deque[ReceivedFrame] = deque(maxlen=limit)
        self.sent: deque[SentFrame] = deque(maxlen=limit)
        self.trace_t: list[float] = []
        self.trace_mA: list[tuple[float, ...]] = []
        self._before: tuple[float, ...] | None = None  # the current before the oldest change kept (None: none)
        self._before_since = math.nan
        self._changes_dropped = 0
        self.clear()

    def clear(self) -> None:
        """Forget the frames and the gap statistics (the delivered-current changes stay: they are state)."""
        self.frames.clear()
        self.sent.clear()
        #: Entries forgotten because the record was full, per kind (the current changes' since the start).
        self.dropped = {"frames": 0, "sent": 0, "current_changes": self._changes_dropped}
        #: Frames received since the last clear (kept or not).
        self.received_count = 0
        self.max_gap_s = 0.0
        self.last_valid_s = math.nan

    def receive(self, frame: ReceivedFrame) -> None:
        """Record a received frame."""
        if len(self.frames) == self.limit:
            self.dropped["frames"] += 1
        self.frames.append(frame)
        self.received_count += 1
        if frame.valid:
            if not math.isnan(self.last_valid_s):
                self.max_gap_s = max(self.max_gap_s, frame.t_s - self.last_valid_s)
            self.last_valid_s = frame.t_s

    def send(self, frame: SentFrame) -> None:
        """Record what was sent."""
        if len(self.sent) == self.limit:
            self.dropped["sent"] += 1
        self.sent.append(frame)

    def set_delivered(self, t_s: float, currents_mA: tuple[float, ...]) -> None:
        """Record the delivered current from ``t_s`` on, if it changed (times never go back)."""
        if self.trace_mA and self.trace_mA[-1] == currents_mA:
            return
        if self.trace_t and t_s < self.trace_t[-1]:
            t_s = self.trace_t[-1]
        self.trace_t.append(t_s)
        self.trace_mA.append(currents_mA)
        if len(self.trace_t) > self.limit:  # forget the older half at once (amortised), keep the newest
            n = len(self.trace_t) - self.limit // 2
            self._before = self.trace_mA[n - 1]  # what was delivered until the oldest change kept...
            self._before_since = self.trace_t[n - 1]  # ...from this change on
            del self.trace_t[:n], self.trace_mA[:n]
            self._changes_dropped += n
            self.dropped["current_changes"] = self._changes_dropped

    def delivered(self, t_s: float, n_channels: int) -> tuple[float, ...]:
        """The current delivered at ``t_s``: the last change at or before it (0 before the first change; before
        the oldest change kept, where older ones were forgotten, the current delivered until that change, or
        NaN for a time before the forgotten change that set it)."""
        i = bisect.bisect_right(self.trace_t, t_s)
        if i:
            return self.trace_mA[i - 1]
        if self._before is None:
            return (0.0,) * n_channels
        return self._before if t_s >= self._before_since else (math.nan,) * n_channels
