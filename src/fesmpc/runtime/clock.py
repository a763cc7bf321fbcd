"""Clocks and the loop timer: absolute deadlines (no drift), per-sample timing, the overrun policy.

The clock is injected: :class:`MonotonicClock` for real time, :class:`FakeClock` for tests, and a loop run
"as fast as possible" uses no deadlines at all (``LoopTimer(realtime=False)``). :func:`sleep_until_ns` is the
wait of :class:`MonotonicClock` on the monotonic clock's nanoseconds, also used by the rig simulator's ticks.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from ..errors import InputError

__all__ = ["Clock", "MonotonicClock", "FakeClock", "OverrunPolicy", "LoopTimer", "sleep_until_ns"]


def sleep_until_ns(t_ns: int, spin_ns: int = 0, wait: Callable[[int], bool] | None = None) -> bool:
    """Return at (or just after) ``time.monotonic_ns()`` = ``t_ns``: wait until ``spin_ns`` before it, then
    spin (the OS wakes a sleeping thread up late by up to a few hundred microseconds).

    Parameters
    ----------
    t_ns : int
        The deadline on the monotonic clock [ns].
    spin_ns : int
        The last part of the wait spent spinning instead of waiting [ns] (0: wait all the way).
    wait : callable, optional
        ``wait(until_ns)`` waits until monotonic time ``until_ns`` [ns] (or returns at once if that has
        passed) and returns whether to go on; False: return False at once, without spinning. Default: sleep
        (``time.sleep``) when ``until_ns`` is in the future.

    Returns
    -------
    bool
        True when the deadline was reached, False when ``wait`` gave up.
    """
    until_ns = t_ns - spin_ns
    if wait is not None:
        if not wait(until_ns):
            return False
    else:
        remaining = until_ns - time.monotonic_ns()
        if remaining > 0:
            time.sleep(remaining / 1e9)
    while time.monotonic_ns() < t_ns:
        pass
    return True


class Clock(Protocol):
    """Source of time [s] that can wait until an absolute time."""

    def now(self) -> float:
        """The current time [s]."""
        ...

    def sleep_until(self, t: float) -> None:
        """Return at (or just after) time ``t``.

        Parameters
        ----------
        t : float
            The deadline [s, on this clock].
        """
        ...


class MonotonicClock:
    """``time.monotonic`` with a sleep that wakes shortly before the deadline and spins the rest.

    Parameters
    ----------
    spin_s : float
        The last part of each wait spent spinning instead of sleeping [s] (the OS wakes up late by up to a
        few hundred microseconds).
    """

    def __init__(self, spin_s: float = 0.0008) -> None:
        self.spin_s = float(spin_s)

    def now(self) -> float:
        """Seconds on the monotonic clock."""
        return time.monotonic()

    def sleep_until(self, t: float) -> None:
        """Return at (or just after) monotonic time ``t`` [s].

        Parameters
        ----------
        t : float
            The deadline on the monotonic clock [s] (NaN or -inf: passed already).
        """
        if not t > -math.inf:  # NaN (e.g. a schedule not started) or -inf: nothing to wait for
            return
        sleep_until_ns(math.ceil(t * 1e9), round(self.spin_s * 1e9))
        while time.monotonic() < t:  # t [s] in ns may round down by a few ns (uptime over 100 days)
            pass


class FakeClock:
    """A clock for tests: time advances only when waited on or advanced explicitly.

    Parameters
    ----------
    t0 : float
        Initial time [s].
    """

    def __init__(self, t0: float = 0.0) -> None:
        self.t = float(t0)

    def now(self) -> float:
        """Current fake time [s]."""
        return self.t

    def sleep_until(self, t: float) -> None:
        """Jump to ``t`` if it is in the future.

        Parameters
        ----------
        t : float
            The deadline [s, fake time].
        """
        self.t = max(self.t, float(t))

    def advance(self, dt: float) -> None:
        """Let ``dt`` seconds pass (e.g. a slow computation).

        Parameters
        ----------
        dt : float
            Time that passes [s].
        """
        self.t += float(dt)


@dataclass(frozen=True)
class OverrunPolicy:
    """What to do when a sample's work ends after the next sample's deadline.

    Attributes
    ----------
    on_miss : {"skip", "hold"}
        ``skip``: drop the sample slots whose deadlines passed (time stays aligned with the schedule);
        ``hold``: run the next sample at once, late (the stimulator holds the last command meanwhile).
    max_consecutive : int
        Stop the controller (stimulation off, or the fallback controller) after this many overruns in a row.
    """

    on_miss: Literal["skip", "hold"] = "skip"
    max_consecutive: int = 5

    def __post_init__(self) -> None:
        if self.on_miss not in ("skip", "hold"):
            raise InputError(f"`on_miss` must be 'skip' or 'hold', got {self.on_miss!r}")
        if not (isinstance(self.max_consecutive, int) and self.max_consecutive >= 1):
            raise InputError(f"`max_consecutive` must be an integer >= 1, got {self.max_consecutive!r}")


class LoopTimer:
    """Paces a loop on absolute deadlines ``t0 + k dt`` and records every sample's timing.

    Parameters
    ----------
    dt : float
        Period [s].
    clock : Clock, optional
        Time source (default :class:`MonotonicClock`).
    realtime : bool
        False: never wait (simulation as fast as possible); timings are still recorded.
    policy : OverrunPolicy
        Handling of missed deadlines.
    """

    def __init__(
        self, dt: float, clock: Clock | None = None, *, realtime: bool = True, policy: OverrunPolicy | None = None
    ) -> None:
        self.dt = float(dt)
        self.clock = clock or MonotonicClock()
        self.realtime = bool(realtime)
        self.policy = policy or OverrunPolicy()
        self.t0 = math.nan
        self.overruns = 0
        self.skipped = 0
        self.consecutive = 0
        self.max_consecutive_seen = 0
        self._lateness: list[float] = []
        self._busy: list[float] = []

    def start(self, t0: float | None = None) -> None:
        """Start the schedule now (or at ``t0``).

        Parameters
        ----------
        t0 : float, optional
            Time of sample 0 [s, on the clock] (default: now).
        """
        self.t0 = self.clock.now() if t0 is None else float(t0)

    def deadline(self, k: int) -> float:
        """Absolute deadline of sample ``k`` [s].

        Parameters
        ----------
        k : int
            Sample index [count, 0 at :meth:`start`].
        """
        return self.t0 + k * self.dt

    def wait(self, k: int) -> float:
        """Wait for sample ``k``'s deadline; return its lateness [s] (0 in simulation).

        Parameters
        ----------
        k : int
            Sample index [count].
        """
        if not self.realtime:
            return 0.0
        self.clock.sleep_until(self.deadline(k))
        late = self.clock.now() - self.deadline(k)
        self._lateness.append(late)
        return late

    def finish(self, k: int, started: float) -> tuple[int, bool]:
        """Sample ``k`` (begun at clock time ``started``) is done. Returns the next sample index (skipping
        missed slots under the ``skip`` policy) and whether the overrun limit was reached.

        Parameters
        ----------
        k : int
            Sample index [count].
        started : float
            When the sample's work began [s, on the clock].
        """
        now = self.clock.now()
        self._busy.append(now - started)
        if not self.realtime:
            return k + 1, False
        if now > self.deadline(k + 1):
            self.overruns += 1
            self.consecutive += 1
            self.max_consecutive_seen = max(self.max_consecutive_seen, self.consecutive)
            nxt = k + 1
            if self.policy.on_miss == "skip":
                nxt = max(k + 1, int(math.floor((now - self.t0) / self.dt)) + 1)
                self.skipped += nxt - (k + 1)
            return nxt, self.consecutive >= self.policy.max_consecutive
        self.consecutive = 0
        return k + 1, False

    def record_external(self, late: float, busy: float, overran: bool | None) -> bool:
        """Account for a sample paced by someone else (a rig streaming samples); returns whether the overrun
        limit was reached.

        Parameters
        ----------
        late : float
            The sample's lateness [s] (NaN: unknown, not recorded).
        busy : float
            The sample's busy time [s].
        overran : bool or None
            Whether it overran (None: unknown, e.g. no new sample came; the count of overruns in a row is
            then left as it is) [flag].
        """
        if math.isfinite(late):
            self._lateness.append(late)
        self._busy.append(busy)
        if overran is None:
            return False
        if overran:
            self.overruns += 1
            self.consecutive += 1
            self.max_consecutive_seen = max(self.max_consecutive_seen, self.consecutive)
            return self.consecutive >= self.policy.max_consecutive
        self.consecutive = 0
        return False

    def summary(self) -> dict[str, float]:
        """Jitter and overruns: lateness median/p99/max [ms], busy time median/p99 [ms], counts."""
        late = np.asarray(self._lateness) * 1e3
        busy = np.asarray(self._busy) * 1e3

        def q(a: np.ndarray, p: float) -> float:
            return float(np.percentile(a, p)) if len(a) else math.nan

        return {
            "samples": float(len(self._busy)),
            "overruns": float(self.overruns),
            "skipped_samples": float(self.skipped),
            "max_consecutive_overruns": float(self.max_consecutive_seen),
            "lateness_median_ms": q(late, 50),
            "lateness_p99_ms": q(late, 99),
            "lateness_max_ms": float(late.max()) if len(late) else math.nan,
            "busy_median_ms": q(busy, 50),
            "busy_p99_ms": q(busy, 99),
        }
