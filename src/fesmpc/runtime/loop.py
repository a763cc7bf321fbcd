"""The session loop: one loop for every protocol, controller and rig, in simulation or in real time.

Every sample: wait for the deadline (real time only), read the rig, check the reading (safety supervisor),
estimate the state, ask the controller (or the fallback), check and limit the command, write the rig, record
and log. Stimulation is set to zero on every way out of the loop (``finally``): normal end, supervisor abort,
Ctrl-C, SIGTERM, a stop file, or any exception.
"""

from __future__ import annotations

import gc
import math
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..control.base import Controller
from ..control.reference import ReferenceTrajectory
from ..estimation import StateEstimator
from ..model import Stimulation
from ..results import TimeSeries
from .clock import Clock, LoopTimer, OverrunPolicy
from .log import COLUMNS, SessionLog
from .rig import Rig
from .safety import Event, SessionAbort, Supervisor, SupervisorConfig

__all__ = ["SessionRecord", "SessionOptions", "EmergencyStop", "run_session"]


class EmergencyStop(Exception):
    """The operator stopped the session (SIGTERM or a stop file); stimulation is off."""


@dataclass(frozen=True)
class SessionOptions:
    """How the loop is paced and stopped.

    Attributes
    ----------
    realtime : bool
        Pace on absolute deadlines ``t0 + k dt`` (False: as fast as possible, for simulation). A paced loop
        (this or ``sync_to_rig``) runs with Python's cyclic garbage collector paused (re-enabled on the way
        out): a full collection takes tens of milliseconds.
    clock : Clock or None
        Time source for real time (default: the monotonic clock); tests inject a fake clock.
    overrun : OverrunPolicy
        Handling of missed deadlines.
    stop_file : Path or None
        The session stops (stimulation off) as soon as this file exists.
    handle_signals : bool
        Turn SIGTERM into an emergency stop while the loop runs (main thread only). Ctrl-C (SIGINT) always
        stops the loop.
    sync_to_rig : bool
        The rig is the clock master (a network rig streaming one sample per period): the loop runs on the
        rig's samples (``read`` waits for the next one) and takes the sample number from the rig, so two
        clocks never drift apart. Lateness is how much later a sample arrived, relative to the rig's stamp
        on it, than the quickest sample so far (arrival minus stamp is the clock offset plus the transit;
        its running minimum is the baseline); an overrun is a sample finished after the next one was due.
    """

    realtime: bool = False
    clock: Clock | None = None
    overrun: OverrunPolicy = field(default_factory=OverrunPolicy)
    stop_file: Path | None = None
    handle_signals: bool = True
    sync_to_rig: bool = False


@dataclass
class SessionRecord:
    """What one run of the loop recorded.

    Attributes
    ----------
    series : TimeSeries
        One row per executed sample.
    events : list of Event
        Supervisor interventions and other incidents.
    completed : bool
        Whether all samples ran.
    stop_reason : str
        ``"completed"`` or why the session stopped early.
    timing : dict
        Jitter and overrun summary of the loop timer.
    """

    series: TimeSeries
    events: list[Event] = field(default_factory=list)
    completed: bool = True
    stop_reason: str = "completed"
    timing: dict[str, float] = field(default_factory=dict)


def _on_sigterm(signum: int, frame: Any) -> None:
    raise EmergencyStop("SIGTERM received")


def run_session(
    rig: Rig,
    estimator: StateEstimator,
    controller: Controller,
    reference: ReferenceTrajectory,
    n_steps: int,
    stimulation: Stimulation,
    *,
    supervisor: Supervisor | None = None,
    fallback: Controller | None = None,
    log: SessionLog | None = None,
    options: SessionOptions | None = None,
    t_offset: float = 0.0,
    on_sample: Callable[[int, dict[str, float]], None] | None = None,
) -> SessionRecord:
    """Run ``n_steps`` control samples.

    Parameters
    ----------
    rig : Rig
        Sensors and stimulator (simulated, or a real rig over the network). Events the rig reports in an
        ``events`` list (e.g. malformed datagrams) are copied into the supervisor's events and the log.
    estimator : StateEstimator
        Velocity and activation estimation from the measured angle and the stimulation sent.
    controller : Controller
        The feedback law; its reference is set to ``reference``.
    reference : ReferenceTrajectory
        Reference on the control grid (with the horizon beyond the last sample).
    n_steps : int
        Number of samples.
    stimulation : Stimulation
        The participant's stimulator settings (current conversion, hard limit).
    supervisor : Supervisor, optional
        Safety checks (default: the default limits with the participant's current limit).
    fallback : Controller, optional
        Takes over if the controller fails (otherwise a failure stops the session).
    log : SessionLog, optional
        Crash-safe log receiving every sample and event as it happens.
    options : SessionOptions, optional
        Pacing and stopping.
    t_offset : float
        Added to the recorded times [s] (phases of a sequence).
    on_sample : callable, optional
        Called after every sample with ``(k, row)``.

    Raises
    ------
    KeyboardInterrupt, EmergencyStop
        After stimulation was set to zero and the log closed.
    """
    opts = options or SessionOptions()
    dt = reference.dt
    sup = supervisor or Supervisor(SupervisorConfig(u_max=min(1.0, stimulation.u_max)), dt=dt)
    sup.reset()
    timer = LoopTimer(dt, opts.clock, realtime=opts.realtime, policy=opts.overrun)
    clock = timer.clock
    controller.set_reference(reference)
    if opts.realtime:  # compiled code loaded before the first deadline
        for part in (controller, fallback, rig):
            if part is not None and hasattr(part, "warmup"):
                part.warmup()
    controller.reset()
    if fallback is not None:
        fallback.set_reference(reference)
        fallback.reset()
    estimator.reset()
    cols = {name: np.full(n_steps, np.nan) for name in COLUMNS}
    n = 0
    u_prev = 0.0
    thr, span = stimulation.I_thr_mA, stimulation.I_sat_mA - stimulation.I_thr_mA
    logged_events = 0
    stop_reason = "completed"
    completed = False
    using_fallback = False
    perf = time.perf_counter
    old_handler = None
    rig_paced = opts.sync_to_rig
    # a paced loop runs with the cyclic garbage collector off: a full collection of this process's objects
    # takes tens of milliseconds, several missed deadlines (so no collection here either: a network rig is
    # already streaming); reference counting still frees everything the loop allocates
    gc_paused = (opts.realtime or rig_paced) and gc.isenabled()
    try:  # everything that changes process state is undone in the finally, even a SIGTERM right here
        if opts.handle_signals and threading.current_thread() is threading.main_thread():
            old_handler = signal.signal(signal.SIGTERM, _on_sigterm)
        if gc_paused:
            gc.disable()
        pending = None
        seq0, t_first, offset = 0, 0.0, math.inf
        if rig_paced:
            pending = rig.read()
            if not pending.fresh or pending.seq < 0:
                raise SessionAbort("the rig sent no numbered sample to start the session on")
            seq0, t_first = pending.seq, clock.now()
            # arrival time minus the rig's stamp: clock offset plus transit; its smallest value so far is the
            # baseline of the lateness (a first sample that happened to arrive late must not bias it)
            offset = t_first - pending.t if math.isfinite(pending.t) else math.inf
            timer.start(t_first)
        else:
            timer.start()
        k = 0
        while k < n_steps:
            if opts.stop_file is not None and opts.stop_file.exists():
                raise EmergencyStop(f"stop file {opts.stop_file} found")
            if rig_paced:
                if pending is not None:
                    r, pending = pending, None
                else:
                    r = rig.read()
                started = clock.now()
                if r.fresh:
                    k = r.seq - seq0
                    if k >= n_steps:
                        break
                if r.fresh and math.isfinite(r.t):
                    seen = started - r.t
                    # the baseline creeps up 1e-4 dt per sample to follow a drift of the two clocks (100 ppm);
                    # a sample stamped more than dt in the future (a glitch) does not move it
                    if not math.isfinite(offset):
                        offset = seen
                    elif seen >= offset - dt:
                        offset = min(offset + 1e-4 * dt, seen)
                    late = started - (r.t + offset)
                else:
                    late = math.nan
            else:
                late = timer.wait(k)
                started = clock.now()
                r = rig.read()
            t = t_offset + k * dt
            ok = sup.check_reading(r, k, t)
            x = estimator.update(r.angle_rad, u_prev) if ok else estimator.invalidate(u_prev)
            if sup.using_fallback and not using_fallback:
                using_fallback = True
                assert fallback is not None
                fallback.reset()
            active = fallback if using_fallback else controller
            u = 0.0
            u_cmd = math.nan
            step_time = math.nan
            if ok and sup.may_control():
                t0 = perf()
                try:
                    u_cmd = active.step(x, k)
                except Exception as err:  # noqa: BLE001 - any controller failure: stimulation off
                    step_time = perf() - t0
                    sup.controller_failed(k, t, f"controller raised {type(err).__name__}: {err}", fallback is not None)
                else:
                    step_time = perf() - t0
                    v = sup.command(u_cmd, k, t)
                    if v is None:
                        sup.controller_failed(k, t, f"controller returned {u_cmd!r}, outside [0, 1]", fallback is not None)
                    else:
                        u = v
            u = sup.applied(u)
            rig.write(u)
            written = clock.now()
            truth = rig.true_state()
            info = active.info() if active.name == "nmpc" else None
            row = (
                t, r.angle_rad, truth[0] if truth is not None else math.nan,
                reference.theta[k] if reference.active[k] else math.nan, x[1], x[2],
                truth[2] if truth is not None else math.nan, truth[3] if truth is not None else math.nan,
                u_cmd, u, thr + u * span if u > 0.0 else 0.0, r.torque_Nm, step_time,
                info.J if info is not None else math.nan, info.iterations if info is not None else 0.0,
                late, written - started,
            )
            if n == len(cols["t"]):
                # more rows than samples: against a rig, a sample that arrived after its read timed out (a
                # stale row was recorded for it) is recorded again when it comes
                cols = {name: np.concatenate([c, np.full(max(len(c), 16), np.nan)]) for name, c in cols.items()}
            for name, v in zip(COLUMNS, row):
                cols[name][n] = v
            n += 1
            u_prev = u
            if log is not None:
                log.sample(row)
            rig_events = getattr(rig, "events", None)
            if rig_events:
                while rig_events:
                    e = rig_events.pop(0)
                    sup.event(k, t, f"rig_{e.get('kind', 'event')}", str(e.get("detail", "")))
            while logged_events < len(sup.events):
                if log is not None:
                    log.event(sup.events[logged_events].to_dict())
                logged_events += 1
            if on_sample is not None:
                on_sample(k, dict(zip(COLUMNS, row)))
            if rig_paced:
                done = clock.now()
                # unknown for a stale reading (no sample to be late for): the overrun count is left as it is
                overran = done > r.t + offset + dt if r.fresh and math.isfinite(late) else None
                too_many = timer.record_external(late, done - started, overran)
                if overran:
                    sup.event(k, t, "deadline_missed", f"sample {k} finished after the next sample was due")
                nxt = k + 1
            else:
                nxt, too_many = timer.finish(k, started)
                if nxt > k + 1:
                    sup.event(k, t, "deadline_missed", f"sample {k} overran; skipped {nxt - k - 1} sample(s)")
                elif timer.consecutive:
                    sup.event(k, t, "deadline_missed", f"sample {k} overran the next deadline")
            if too_many:
                timer.consecutive = 0
                sup.controller_failed(k, t, f"{opts.overrun.max_consecutive} deadlines missed in a row", fallback is not None)
            k = nxt
        completed = True
    except SessionAbort as err:
        stop_reason = f"stopped by the supervisor: {err}"
    except EmergencyStop as err:
        stop_reason = f"emergency stop: {err}"
        sup.event(n, t_offset + n * dt, "emergency_stop", str(err))
        raise
    except KeyboardInterrupt:
        stop_reason = "emergency stop: keyboard interrupt"
        sup.event(n, t_offset + n * dt, "emergency_stop", "keyboard interrupt (Ctrl-C)")
        raise
    except BaseException as err:
        stop_reason = f"error: {type(err).__name__}: {err}"
        sup.event(n, t_offset + n * dt, "error", stop_reason)
        raise
    finally:
        try:
            rig.stop_stimulation()
        finally:
            if gc_paused:
                gc.enable()
            if old_handler is not None:
                signal.signal(signal.SIGTERM, old_handler)
            timing = timer.summary()
            if log is not None:
                for e in sup.events[logged_events:]:
                    log.event(e.to_dict())
                log.close({"stop_reason": stop_reason, "completed": completed, "samples": n, "timing": timing})
    series = TimeSeries(**{name: col[:n].copy() for name, col in cols.items()})
    return SessionRecord(series, list(sup.events), completed, stop_reason, timing)
