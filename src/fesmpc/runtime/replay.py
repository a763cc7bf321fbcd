"""A crash-safe session log played back on the live monitor's page (``fesmpc monitor --replay``).

The samples go out at the pace they were recorded (their times ``t``), divided by the speed, and each event
when the replay reaches its time; the page shows REPLAY and has nothing to stop. A log cut short (a killed
process) plays up to its last sample.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..results.series import FIELDS
from .log import LogContents, read_log
from .monitor import MonitorServer

__all__ = ["replay_log", "check_speed", "MAX_SPEED"]

#: The fastest replay [-] (x real time).
MAX_SPEED = 1000.0


def check_speed(speed: float) -> float:
    """``speed`` if it is a replay speed in (0, :data:`MAX_SPEED`], else an :class:`InputError`.

    Parameters
    ----------
    speed : float
        Replay speed (1: real time) [-].
    """
    if (
        isinstance(speed, bool)
        or not isinstance(speed, (int, float))
        or not (math.isfinite(speed) and 0.0 < speed <= MAX_SPEED)
    ):
        raise InputError(f"the replay speed must be in (0, {MAX_SPEED:g}] (1: real time), got {speed!r}")
    return float(speed)


def replay_log(log: LogContents | str | Path, server: MonitorServer, *, speed: float = 1.0) -> LogContents:
    """Play ``log`` on ``server``'s page at ``speed`` times real time; returns the log read.

    The server must have been started; the session's end (with its result folder) is left to the caller
    (:meth:`MonitorServer.end`).

    Parameters
    ----------
    log : LogContents, str or Path
        The log, or its path.
    server : MonitorServer
        A started monitor.
    speed : float
        Replay speed (1: real time, 10: ten times faster) [-], in (0, 1000].
    """
    speed = check_speed(speed)
    contents = log if isinstance(log, LogContents) else read_log(log)
    s = contents.series
    n = len(s)
    cols = {f: (getattr(s, f) if getattr(s, f) is not None else np.full(n, np.nan)) for f in FIELDS}
    events = sorted(contents.events, key=_event_time)
    feed = server.begin(contents.metadata, mode="replay", speed=speed)
    t0 = float(s.t[0]) if n else 0.0
    start = time.monotonic()
    j = 0
    for i in range(n):
        t = float(s.t[i])
        wait = start + (t - t0) / speed - time.monotonic()
        if wait > 0.002:
            time.sleep(wait)
        feed.sample(i, {f: float(cols[f][i]) for f in FIELDS})
        while j < len(events) and _event_time(events[j]) <= t:
            feed.event(events[j])
            j += 1
    for e in events[j:]:
        feed.event(e)
    feed.close()
    return contents


def _event_time(event: dict) -> float:
    t = event.get("t")
    return float(t) if isinstance(t, (int, float)) and math.isfinite(t) else -math.inf
