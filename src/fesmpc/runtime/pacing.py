"""How the session loop is paced: by the host's clock (:class:`TimerPacing`: deadlines ``t0 + k dt``) or by
the rig's samples (:class:`RigPacing`: a network rig streaming one sample per period is the clock master).

Both acquire a :class:`Sample` (its index, the reading, when the loop started on it and how late) and, once
the sample is done, say which sample comes next and whether too many deadlines were missed in a row.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

from ..plant import Reading
from .clock import LoopTimer
from .rig import Rig
from .safety import SessionAbort, Supervisor

__all__ = ["Sample", "Pacing", "TimerPacing", "RigPacing"]


@dataclass
class Sample:
    """One acquired sample: its index ``k``, the reading, when the loop started on it [s] and how late [s]."""

    k: int
    reading: Reading
    started: float
    late: float


class Pacing(Protocol):
    """What the loop asks of its pacing."""

    def start(self) -> None:
        """Start the clock (or wait for the rig's first sample)."""
        ...

    def acquire(self, k: int) -> Sample:
        """Sample ``k`` (or the rig's next one)."""
        ...

    def finish(self, s: Sample, sup: Supervisor, t: float) -> tuple[int, bool]:
        """The next sample to run and whether too many deadlines were missed in a row."""
        ...


class TimerPacing:
    """The host's clock paces the loop: wait for the deadline ``t0 + k dt``, then read the rig.

    Parameters
    ----------
    rig : Rig
        What the loop reads.
    timer : LoopTimer
        The deadlines and their statistics.
    """

    def __init__(self, rig: Rig, timer: LoopTimer) -> None:
        self.rig, self.timer, self.clock = rig, timer, timer.clock

    def start(self) -> None:
        """Start the clock."""
        self.timer.start()

    def acquire(self, k: int) -> Sample:
        """Wait for sample ``k``'s deadline and read the rig."""
        late = self.timer.wait(k)
        started = self.clock.now()
        return Sample(k, self.rig.read(), started, late)

    def finish(self, s: Sample, sup: Supervisor, t: float) -> tuple[int, bool]:
        """The next sample to run and whether too many deadlines were missed in a row."""
        k = s.k
        nxt, too_many = self.timer.finish(k, s.started)
        if nxt > k + 1:
            sup.event(k, t, "deadline_missed", f"sample {k} overran; skipped {nxt - k - 1} sample(s)")
        elif self.timer.consecutive:
            sup.event(k, t, "deadline_missed", f"sample {k} overran the next deadline")
        return nxt, too_many


class RigPacing:
    """The rig is the clock master: the loop runs on its samples (``read`` waits for the next one) and takes
    the sample number from the rig, so two clocks never drift apart.

    Lateness is how much later a sample arrived, relative to the rig's stamp on it, than the quickest sample
    so far: arrival minus stamp is the clock offset plus the transit, and its running minimum is the baseline
    (a first sample that happened to arrive late must not bias it). The baseline creeps up 1e-4 dt per
    sample to follow a drift of the two clocks (100 ppm); a sample stamped more than dt in the future (a
    glitch) does not move it.

    Parameters
    ----------
    rig : Rig
        The rig, streaming numbered samples.
    timer : LoopTimer
        Records the lateness and overruns.
    dt : float
        The period [s].
    """

    def __init__(self, rig: Rig, timer: LoopTimer, dt: float) -> None:
        self.rig, self.timer, self.clock, self.dt = rig, timer, timer.clock, dt
        self.seq0 = 0
        self.offset = math.inf
        self.pending: Reading | None = None

    def start(self) -> None:
        """Wait for the rig's first numbered sample and start on it."""
        first = self.rig.read()
        if not first.fresh or first.seq < 0:
            raise SessionAbort("the rig sent no numbered sample to start the session on")
        t_first = self.clock.now()
        self.seq0, self.pending = first.seq, first
        self.offset = t_first - first.t if math.isfinite(first.t) else math.inf
        self.timer.start(t_first)

    def acquire(self, k: int) -> Sample:
        """The rig's next sample (a stale reading keeps ``k``)."""
        if self.pending is not None:
            r, self.pending = self.pending, None
        else:
            r = self.rig.read()
        started = self.clock.now()
        if r.fresh:
            k = r.seq - self.seq0
        late = math.nan
        if r.fresh and math.isfinite(r.t):
            seen = started - r.t
            if not math.isfinite(self.offset):
                self.offset = seen
            elif seen >= self.offset - self.dt:
                self.offset = min(self.offset + 1e-4 * self.dt, seen)
            late = started - (r.t + self.offset)
        return Sample(k, r, started, late)

    def finish(self, s: Sample, sup: Supervisor, t: float) -> tuple[int, bool]:
        """The next sample and whether too many deadlines were missed in a row. An overrun is a sample
        finished after the next one was due; unknown for a stale reading (no sample to be late for), which
        leaves the overrun count as it is."""
        done = self.clock.now()
        r = s.reading
        overran = done > r.t + self.offset + self.dt if r.fresh and math.isfinite(s.late) else None
        too_many = self.timer.record_external(s.late, done - s.started, overran)
        if overran:
            sup.event(s.k, t, "deadline_missed", f"sample {s.k} finished after the next sample was due")
        return s.k + 1, too_many
