"""The session loop: one loop for every protocol, controller and rig, in simulation or in real time.

Every sample: wait for the deadline (real time only), read the rig, check the reading (safety supervisor),
estimate the state, ask the controller (or the fallback), check and limit the command, write the rig, record
and log. Stimulation is set to zero on every way out of the loop (``finally``): normal end, supervisor abort,
Ctrl-C, SIGTERM, a stop file, a stop source (the live monitor's STOP), or any exception.

The roles it runs are complete protocols, called directly: :class:`~fesmpc.runtime.rig.Rig`,
:class:`~fesmpc.estimation.base.Estimator`, :class:`~fesmpc.control.base.Controller`,
:class:`~fesmpc.runtime.stops.StopSource` and :class:`~fesmpc.runtime.taps.Tap`.
"""

from __future__ import annotations

import gc
import math
import signal
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np

from ..control.base import Controller
from ..control.reference import ReferenceTrajectory
from ..estimation import Estimator
from ..model import Stimulation
from ..results import TimeSeries
from ..results.series import FIELDS
from .clock import Clock, LoopTimer, OverrunPolicy
from .command import Command, check_inputs, supervised_step
from .log import SessionLog
from .motor_guard import MotorGuard
from .pacing import Pacing, RigPacing, Sample, TimerPacing
from .rig import Rig
from .safety import Event, RigFault, SessionAbort, Supervisor, SupervisorConfig
from .stops import EmergencyStop, StopCause, StopSource
from .taps import Tap

__all__ = ["SessionRecord", "SessionOptions", "EmergencyStop", "StopCause", "StopSource", "run_session"]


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
    stop_sources : tuple of StopSource
        More ways to stop (the live monitor): asked before every sample and again when its deadline has
        come; a reason they give ends the session like the stop file, with that reason in the log.
    handle_signals : bool
        Turn SIGTERM into an emergency stop (:attr:`~fesmpc.runtime.stops.StopCause.SIGTERM`) while the loop
        runs (main thread only). Ctrl-C (SIGINT) always stops the loop.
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
    stop_sources: tuple[StopSource, ...] = ()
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


class _Recorder:
    """The session's time series, recorded by field name, and the log it streams to."""

    def __init__(self, n_steps: int, log: SessionLog | None, taps: Sequence[Tap] = ()) -> None:
        self.cols = {name: np.full(n_steps, np.nan) for name in FIELDS}
        self.n = 0
        self.log = log
        self.taps = list(taps)
        self.failed_taps: list[str] = []
        self.logged_events = 0

    def add(self, row: Mapping[str, float]) -> None:
        """Record one sample; ``row`` maps every :class:`TimeSeries` field to its value."""
        if self.n == len(self.cols["t"]):
            # more rows than samples: against a rig, a sample that arrived after its read timed out (a
            # stale row was recorded for it) is recorded again when it comes
            self.cols = {name: np.concatenate([c, np.full(max(len(c), 16), np.nan)]) for name, c in self.cols.items()}
        for name in FIELDS:
            self.cols[name][self.n] = row[name]
        self.n += 1
        if self.log is not None:
            self.log.sample(row)
        if self.taps:
            n = self.n - 1
            self._to_taps(lambda tap: tap.sample(n, row))

    def events(self, events: list[Event]) -> None:
        """Log (and tap) the events not logged yet."""
        while self.logged_events < len(events):
            e = events[self.logged_events].to_dict()
            if self.log is not None:
                self.log.event(e)
            if self.taps:
                self._event_to_taps(e)
            self.logged_events += 1

    def _event_to_taps(self, e: dict[str, Any]) -> None:
        self._to_taps(lambda tap: tap.event(e))

    def _to_taps(self, feed: Callable[[Tap], None]) -> None:
        for tap in list(self.taps):
            try:
                feed(tap)
            except Exception as err:  # noqa: BLE001 - not a safety guard: an output (LSL, the monitor) never stops a session; the failing tap is dropped and the drop logged
                self.taps.remove(tap)
                self.failed_taps.append(f"{type(tap).__name__}: {type(err).__name__}: {err}")

    def close_taps(self) -> None:
        """Tell the taps the session ended."""
        for tap in self.taps:
            try:
                tap.close()
            except Exception:  # noqa: BLE001 - not a safety guard: the session is over (stimulation off); a tap's close cannot change it
                pass

    def series(self) -> TimeSeries:
        """The samples recorded so far."""
        return TimeSeries(**{name: col[: self.n].copy() for name, col in self.cols.items()})


def _prepare(
    controller: Controller,
    fallback: Controller | None,
    rig: Rig,
    estimator: Estimator,
    reference: ReferenceTrajectory,
    guard: MotorGuard | None,
) -> None:
    """Set the reference, load the compiled code before the first sample (so that no control step pays for
    it), and reset every role."""
    for ctrl in (controller, fallback):
        if ctrl is not None:
            ctrl.set_reference(reference)
            ctrl.warmup()
            ctrl.reset()
    rig.warmup()
    estimator.warmup()
    estimator.reset()
    if guard is not None:
        guard.reset()


class _Session:
    """One session's roles and running state; :meth:`sample` is one pass of the loop."""

    def __init__(
        self,
        rig: Rig,
        estimator: Estimator,
        controllers: tuple[Controller, Controller | None],
        reference: ReferenceTrajectory,
        stimulation: Stimulation,
        sup: Supervisor,
        timer: LoopTimer,
        opts: SessionOptions,
        rec: _Recorder,
        t_offset: float,
        on_sample: Callable[[int, dict[str, float]], None] | None,
    ) -> None:
        self.rig, self.estimator, self.reference, self.sup, self.timer = rig, estimator, reference, sup, timer
        self.controller, self.fallback = controllers
        self.stimulation = stimulation
        self.opts, self.rec, self.t_offset, self.on_sample = opts, rec, t_offset, on_sample
        self.pacing: Pacing = RigPacing(rig, timer, reference.dt) if opts.sync_to_rig else TimerPacing(rig, timer)
        self.u_prev = 0.0
        self.guard: MotorGuard | None = None  # a rig with a knee motor: the supervisor's rules for it
        self.tau_prev = 0.0  # the motor torque held since the last sample [N m]
        self.using_fallback = False
        self.signals: _ProcessState | None = None  # where a SIGTERM is noted (set by run_session)

    def t_now(self) -> float:
        """The time of the next unrecorded sample [s] (where a stop is logged)."""
        return self.t_offset + self.rec.n * self.reference.dt

    def run(self, n_steps: int) -> None:
        """Run samples until ``n_steps`` (the rig's sample numbers past it end the session too)."""
        self.pacing.start()
        k = 0
        while k < n_steps:
            self.check_stop()
            s = self.pacing.acquire(k)
            if s.k >= n_steps:
                break
            self.check_stop()  # a stop that came while waiting for this sample: no command is computed for it
            k = self.sample(s)

    def check_stop(self) -> None:
        """Raise :class:`EmergencyStop` if a SIGTERM came, the stop file exists or a stop source asks to stop
        (its incidents, such as who pressed STOP, logged first)."""
        if self.signals is not None and self.signals.sigterm_received:
            raise EmergencyStop("SIGTERM received", StopCause.SIGTERM)
        if self.opts.stop_file is not None and self.opts.stop_file.exists():
            raise EmergencyStop(f"stop file {self.opts.stop_file} found", StopCause.STOP_FILE)
        for src in self.opts.stop_sources:
            reason = src.stop_requested()
            if reason is not None:
                self.source_events(self.rec.n, self.t_now())
                raise EmergencyStop(reason, StopCause.STOP_SOURCE)

    def source_events(self, k: int, t: float) -> None:
        """Copy the stop sources' incidents to the supervisor's events (and so to the log)."""
        for src in self.opts.stop_sources:
            for kind, detail in src.drain_events():
                self.sup.event(k, t, kind, detail)

    def rig_events(self, k: int, t: float) -> None:
        """Copy the rig's incidents (e.g. malformed datagrams, a sensor's port) to the supervisor's events."""
        for e in self.rig.drain_events():
            self.sup.event(k, t, f"rig_{e.get('kind', 'event')}", str(e.get("detail", "")))

    def sample(self, s: Sample) -> int:
        """Check the reading, estimate, control (supervised), write the rig, record; the next sample index."""
        sup, k, r = self.sup, s.k, s.reading
        t = self.t_offset + k * self.reference.dt
        ok = sup.check_reading(r, k, t)
        est = self.estimator
        if self.guard is None:
            x = est.update(r.angle_rad, self.u_prev, r.torque_Nm) if ok else est.invalidate(self.u_prev)
        elif ok:
            x = est.update(r.angle_rad, self.u_prev, r.torque_Nm, motor_Nm=self.tau_prev)
        else:
            x = est.invalidate(self.u_prev, motor_Nm=self.tau_prev)
        if sup.using_fallback and not self.using_fallback:
            self.using_fallback = True
            assert self.fallback is not None  # the supervisor switches only when a fallback was given
            self.fallback.reset()
        active = self.fallback if self.using_fallback else self.controller
        assert active is not None
        cmd = supervised_step(sup, self.guard, active, x, k, t, ok, self.fallback is not None)
        u = sup.applied(cmd.u)
        requested_mA = self.stimulation.current_mA(u)  # the one conversion of u to mA (0 for u = 0)
        if self.guard is None:
            self.rig.write(u, requested_mA)
        else:
            self.rig.write(u, requested_mA, motor_Nm=cmd.tau)
            self.tau_prev = cmd.tau
        written = self.timer.clock.now()
        row = self.row(s, t, x, cmd, u, requested_mA, active, written - s.started)
        self.rec.add(row)
        if self.rec.failed_taps:
            for reason in self.rec.failed_taps:
                sup.event(k, t, "tap_failed", f"{reason}; the tap is dropped, the session goes on")
            self.rec.failed_taps.clear()
        self.u_prev = u
        self.rig_events(k, t)
        if self.opts.stop_sources:
            self.source_events(k, t)
        self.rec.events(sup.events)
        if self.on_sample is not None:
            self.on_sample(k, row)
        nxt, too_many = self.pacing.finish(s, sup, t)
        if too_many:
            self.timer.consecutive = 0
            sup.controller_failed(
                k, t, f"{self.opts.overrun.max_consecutive} deadlines missed in a row", self.fallback is not None
            )
        return nxt

    def row(
        self,
        s: Sample,
        t: float,
        x: np.ndarray,
        cmd: Command,
        u: float,
        requested_mA: float,
        active: Controller,
        latency: float,
    ) -> dict[str, float]:
        """One sample's values by :class:`TimeSeries` field name."""
        nan, r, k, ref, info = math.nan, s.reading, s.k, self.reference, active.info()
        truth = self.rig.true_state()
        return {
            "t": t,
            "theta": r.angle_rad,
            "theta_true": truth[0] if truth is not None else nan,
            "theta_ref": ref.theta[k] if ref.active[k] else nan,
            "omega_est": x[1],
            "a_est": x[2],
            "a_true": truth[2] if truth is not None else nan,
            "mu_true": truth[3] if truth is not None else nan,
            "u_cmd": cmd.u_cmd,
            "u": u,
            "current_mA": self.rig.delivered_mA(),
            "torque": r.torque_Nm,
            "step_time": cmd.step_time,
            "cost": info.J,
            "iterations": float(info.iterations),
            "lateness": s.late,
            "latency": latency,
            "d_est": self.estimator.disturbance_Nm,
            "mu_est": self.estimator.fitness,
            "current_req_mA": requested_mA,
            "motor_cmd_Nm": cmd.tau_cmd,
            "motor_Nm": nan if self.guard is None else cmd.tau,
        }


def _stopped(err: BaseException, sup: Supervisor, k: int, t: float) -> tuple[str, bool]:
    """Why a session that raised ``err`` stopped, logged as an event where the supervisor has not logged it
    yet; and whether ``err`` ends the session quietly (a supervisor abort or a rig fault: the session's
    record says why) rather than propagating (an emergency stop, Ctrl-C, a bug)."""
    if isinstance(err, RigFault):  # the rig's own fault (a stimulator error): logged as what it is
        sup.event(k, t, err.kind, err.detail + "; stimulation off, session stopped")
        return f"stopped: rig fault: {err.detail}", True
    if isinstance(err, SessionAbort):
        return f"stopped by the supervisor: {err}", True
    if isinstance(err, EmergencyStop):
        sup.event(k, t, "emergency_stop", str(err))
        return f"emergency stop: {err}", False
    if isinstance(err, KeyboardInterrupt):
        sup.event(k, t, "emergency_stop", "keyboard interrupt (Ctrl-C)")
        return "emergency stop: keyboard interrupt", False
    reason = f"error: {type(err).__name__}: {err}"
    sup.event(k, t, "error", reason)
    return reason, False


class _ProcessState:
    """What a session changes in the process while it runs, undone by :meth:`restore`: SIGTERM as an
    emergency stop (main thread only), and in a paced loop the cyclic garbage collector paused (a full
    collection of this process's objects takes tens of milliseconds, several missed deadlines; reference
    counting still frees everything the loop allocates).

    The SIGTERM handler only notes the signal (:attr:`sigterm_received`); the loop raises the emergency stop
    at its next check, before the next sample or when that sample's deadline has come, so within one
    control period. An exception raised from the handler itself would surface wherever the main thread
    happened to be, inside the controller's step (where the supervisor takes any exception for a controller
    failure, and the SIGTERM was then logged as a session the supervisor stopped), a rig's write or the
    log's.
    """

    def __init__(self, opts: SessionOptions) -> None:
        self.handle_signals = opts.handle_signals and threading.current_thread() is threading.main_thread()
        self.gc_paused = (opts.realtime or opts.sync_to_rig) and gc.isenabled()
        self.old_handler: signal.Handlers | Callable[[int, FrameType | None], object] | int | None = None
        self.sigterm_received = False

    def _on_sigterm(self, signum: int, frame: FrameType | None) -> None:
        self.sigterm_received = True

    def change(self) -> None:
        """Install the SIGTERM handler and pause the collector."""
        if self.handle_signals:
            self.old_handler = signal.signal(signal.SIGTERM, self._on_sigterm)
        if self.gc_paused:
            gc.disable()

    def restore(self) -> None:
        """Undo :meth:`change` (whatever part of it was done)."""
        if self.gc_paused:
            gc.enable()
        if self.old_handler is not None:
            signal.signal(signal.SIGTERM, self.old_handler)


def run_session(
    rig: Rig,
    estimator: Estimator,
    controller: Controller,
    reference: ReferenceTrajectory,
    n_steps: int,
    stimulation: Stimulation,
    *,
    supervisor: Supervisor | None = None,
    fallback: Controller | None = None,
    motor_guard: MotorGuard | None = None,
    log: SessionLog | None = None,
    options: SessionOptions | None = None,
    t_offset: float = 0.0,
    on_sample: Callable[[int, dict[str, float]], None] | None = None,
    taps: Sequence[Tap] = (),
) -> SessionRecord:
    """Run ``n_steps`` control samples.

    Parameters
    ----------
    rig : Rig
        Sensors and stimulator (simulated, over the network, or hardware). The incidents it reports
        (:meth:`~fesmpc.runtime.rig.Rig.drain_events`, e.g. malformed datagrams) are copied into the
        supervisor's events and the log; the current it reports delivered is recorded as ``current_mA``.
    estimator : Estimator
        Velocity and activation from the measured angle and the stimulation sent (the chapter's
        :class:`~fesmpc.estimation.StateEstimator`, or :class:`~fesmpc.estimation.DisturbanceEKF`, which also
        gets the reading's torque; its ``disturbance_Nm`` and ``fitness`` are recorded: ``d_est``, ``mu_est``).
    controller : Controller
        The feedback law; its reference is set to ``reference``.
    reference : ReferenceTrajectory
        Reference on the control grid (with the horizon beyond the last sample).
    n_steps : int
        Number of samples.
    stimulation : Stimulation
        The participant's stimulator settings: the conversion of the normalised stimulation to the current
        requested (``current_req_mA``) and written to the rig, and the hard limit.
    supervisor : Supervisor, optional
        Safety checks (default: the default limits with the participant's current limit).
    fallback : Controller, optional
        Takes over if the controller fails (otherwise a failure stops the session).
    motor_guard : MotorGuard, optional
        The knee motor's rules, on a rig with one (required there, refused elsewhere; see
        :func:`~fesmpc.runtime.command.supervised_step`): the controller returns ``(stim, motor_Nm)``.
    log : SessionLog, optional
        Crash-safe log receiving every sample and event as it happens.
    options : SessionOptions, optional
        Pacing and stopping.
    t_offset : float
        Added to the recorded times [s] (phases of a sequence).
    on_sample : callable, optional
        Called after every sample with ``(k, row)``, ``row`` a dict of its :class:`TimeSeries` fields.
    taps : sequence of Tap
        Outputs fed every sample and event without blocking (an LSL outlet, the live monitor); one that raises
        is dropped, with a ``tap_failed`` event, and the session goes on.

    Raises
    ------
    KeyboardInterrupt, EmergencyStop
        After stimulation was set to zero and the log closed.
    """
    opts = options or SessionOptions()
    check_inputs(rig, motor_guard, log)
    sup = supervisor or Supervisor(SupervisorConfig(u_max=min(1.0, stimulation.u_max)), dt=reference.dt)
    sup.reset()
    timer = LoopTimer(reference.dt, opts.clock, realtime=opts.realtime, policy=opts.overrun)
    _prepare(controller, fallback, rig, estimator, reference, motor_guard)
    rec = _Recorder(n_steps, log, taps)
    session = _Session(
        rig, estimator, (controller, fallback), reference, stimulation, sup, timer, opts, rec, t_offset, on_sample
    )
    session.guard = motor_guard
    stop_reason, completed = "completed", False
    state = _ProcessState(opts)
    session.signals = state
    try:  # everything that changes process state is undone in the finally, even a SIGTERM right here
        state.change()
        session.run(n_steps)
        completed = True
    except BaseException as err:
        stop_reason, quiet = _stopped(err, sup, rec.n, session.t_now())
        if not quiet:
            raise
    finally:
        try:
            rig.stop_stimulation()
            session.rig_events(rec.n, session.t_now())  # e.g. whether the stop was acknowledged
            session.source_events(rec.n, session.t_now())
        finally:
            state.restore()
            timing = timer.summary()
            rec.events(sup.events)
            rec.close_taps()
            if log is not None:
                log.close({"stop_reason": stop_reason, "completed": completed, "samples": rec.n, "timing": timing})
    return SessionRecord(rec.series(), list(sup.events), completed, stop_reason, timing)
