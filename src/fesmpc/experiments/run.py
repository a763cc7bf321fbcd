"""Running a protocol: one call, one :class:`~fesmpc.results.TrialResult` (in the spirit of ``solve_ivp``).

:func:`run` takes a :class:`~fesmpc.experiments.config.RunConfig` (every option declared there);
:func:`run_protocol` is the same with the options as keywords. A closed-loop protocol runs as phases on one
rig (:mod:`~fesmpc.experiments.phases`): its regulation, and the fatigue protocol's isometric tests before and
after it; an identification test runs its own phases (:mod:`~fesmpc.experiments.idrun`).
"""

from __future__ import annotations

import math
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..control.base import Controller
from ..control.constant import ConstantStimulation
from ..control.hybrid_nmpc import DEFAULT_HYBRID_FATIGUE_WEIGHT, DEFAULT_MOTOR_WEIGHT, HybridNMPC
from ..control.lqr import LQR
from ..control.nmpc import NMPC
from ..control.pid import PID
from ..control.reference import ReferenceSchedule, ReferenceTrajectory
from ..control.switching import SwitchingController, holding_stimulation
from ..defaults import DT_S
from ..errors import InputError
from ..estimation import DisturbanceEKF, StateEstimator
from ..model import KneeModel, Participant, load_participant
from ..model.actuators import hybrid
from ..plant import make_plant
from ..plant.hybrid import make_hybrid_plant
from ..priority import RealtimeGrant
from ..results import TrialResult
from ..results.metrics import compute_metrics
from ..runtime.log import COLUMNS, STIMULATION_COLUMNS, SessionLog
from ..runtime.loop import SessionOptions
from ..runtime.motor_guard import MotorGuard, MotorLimits
from ..runtime.rig import SimulatedRig
from ..runtime.rig_choice import OpenRig, UdpRigChoice, open_rig
from ..runtime.safety import Supervisor, SupervisorConfig
from ..runtime.taps import Tap
from .config import CONTROLLERS, MOTOR_CONTROLLERS, PLANTS, RunConfig
from .idprotocols import IdentificationProtocol
from .operator import Operator
from .phases import PhasesRecord, SessionPhase, run_phases
from .protocols import Protocol, load_protocol
from .provenance import common_metadata, leg_participant

if TYPE_CHECKING:
    from ..runtime.monitor import MonitorServer

__all__ = ["RunConfig", "run", "run_protocol", "resolve", "CONTROLLERS", "PLANTS"]


def resolve(cfg: RunConfig) -> tuple[Participant, Protocol | IdentificationProtocol]:
    """The participant and the protocol a configuration names, loaded (or as given).

    Parameters
    ----------
    cfg : RunConfig
        The trial.
    """
    part = cfg.participant if isinstance(cfg.participant, Participant) else load_participant(cfg.participant)
    proto = cfg.protocol if not isinstance(cfg.protocol, str) else load_protocol(cfg.protocol)
    return part, proto


def run_protocol(protocol: str | Protocol, participant: str | Participant, **options: Any) -> TrialResult:
    """Run one protocol and return its :class:`~fesmpc.results.TrialResult`.

    Parameters
    ----------
    protocol : str or Protocol
        Built-in name, path to a protocol file, or a :class:`Protocol`.
    participant : str or Participant
        Built-in name, path to a participant file, or a :class:`Participant`.
    **options : Any
        (``options``: name = value) any other field of :class:`~fesmpc.experiments.config.RunConfig`
        (``plant``, ``controller``, ``iterations``, ``seed``, ``observer``, ...); an unknown one is a
        ``TypeError``, a bad value an :class:`~fesmpc.errors.InputError` naming the field.
    """
    return run(RunConfig(protocol=protocol, participant=participant, **options))


def run(cfg: RunConfig, *, operator: Operator | None = None, monitor: MonitorServer | None = None) -> TrialResult:
    """Run the trial described by ``cfg`` (on the in-process leg, a network rig or hardware).

    Everything is checked before anything is opened; on a rig, the experimenter is asked last.

    Parameters
    ----------
    cfg : RunConfig
        The trial.
    operator : Operator, optional
        For an identification test on a rig: confirms the largest current, then sets the arm up before each
        phase (see ``fesmpc.experiments.operator``).
    monitor : MonitorServer, optional
        A started live monitor (:class:`~fesmpc.runtime.monitor.MonitorServer`): the session is streamed to
        its page, and its STOP button is one more stop source (an :class:`~fesmpc.runtime.stops.EmergencyStop`
        with the reason ``"stopped from the monitor"``). Ending it (its ``end()``, with the result folder) is the
        caller's.
    """
    part, proto = resolve(cfg)
    if isinstance(proto, IdentificationProtocol):
        from .idrun import run_identification

        if monitor is not None:
            raise InputError(
                "the live monitor does not show identification tests yet (each test's folder holds its data); "
                "leave out --monitor"
            )
        return run_identification(cfg, part, proto, operator)
    check_trial(cfg, proto, part)
    return _run_trial(cfg, part, proto, monitor)


def check_trial(cfg: RunConfig, proto: Protocol, part: Participant) -> None:
    """Refuse what a closed-loop protocol cannot run with, before anything is opened.

    Parameters
    ----------
    cfg : RunConfig
        The trial.
    proto : Protocol
        Its protocol.
    part : Participant
        The controller's participant.
    """
    if cfg.encoder_counts is not None or cfg.torque_noise_Nm:
        raise InputError("`encoder_counts` and `torque_noise_Nm` apply to identification tests only")
    if proto.isometric is not None and cfg.on_rig:
        raise InputError(
            f"protocol {proto.name!r} has isometric tests, which need the in-process simulated leg (locking the "
            "arm); run its regulation part as a protocol of its own on the rig"
        )
    if cfg.controller in MOTOR_CONTROLLERS and not proto.motor:
        raise InputError(
            f"`controller`: {cfg.controller} drives the knee motor, and protocol {proto.name!r} has none "
            "(a protocol with `motor = true`, e.g. hybrid)"
        )
    if proto.motor and cfg.on_rig and not isinstance(cfg.rig_choice, UdpRigChoice):
        raise InputError(
            f"protocol {proto.name!r} drives the knee motor, which runs on the simulated leg, in process or behind "
            "rig-sim --motor (udp://...), only yet: a rig file has no motor"
        )
    proto.check_for(part)


def _controller(
    cfg: RunConfig, part: Participant, model: KneeModel, protocol: Protocol, dt: float
) -> tuple[Controller, DisturbanceEKF | None]:
    """The trial's controller and its observer (None: the chapter's estimator)."""
    if cfg.controller == "nmpc":
        observer = None
        if cfg.observer != "none":
            observer = DisturbanceEKF.for_participant(part, model, dt, cfg.observer)
        ctrl = NMPC.for_participant(
            part,
            model=model,
            terminal_angle=protocol.terminal_angle,
            iterations=cfg.iterations,
            step=cfg.step,
            dt=dt,
            terminal=cfg.terminal,
            preview=cfg.preview,
            observer=observer,
            fatigue_weight=cfg.fatigue_weight,
        )
        return ctrl, observer
    if cfg.controller == "pid":
        return PID.for_participant(part, dt=dt), None
    if cfg.controller in MOTOR_CONTROLLERS:
        return _hybrid_controller(cfg, part, model, protocol, dt)
    return LQR.for_participant(part, model=model, dt=dt), None


def _hybrid_controller(
    cfg: RunConfig, part: Participant, model: KneeModel, protocol: Protocol, dt: float
) -> tuple[Controller, DisturbanceEKF]:
    """A controller of the hybrid machine on the fatigue observer (the session's estimator, on the knee with the
    motor attached, the motor's torque a known input): fatigue-based switching with a PID or an NMPC on each
    actuator, or the hybrid NMPC sharing the work."""
    attached = KneeModel(part.motor.attached(model.params))
    observer = DisturbanceEKF.for_participant(part, attached, dt, "fatigue")
    nmpc = {"iterations": cfg.iterations, "step": cfg.step, "terminal_angle": protocol.terminal_angle, "dt": dt}
    if cfg.controller == "hybrid-nmpc":
        weights = {
            "motor_weight": DEFAULT_MOTOR_WEIGHT if cfg.motor_weight is None else cfg.motor_weight,
            "fatigue_weight": DEFAULT_HYBRID_FATIGUE_WEIGHT if cfg.fatigue_weight is None else cfg.fatigue_weight,
        }
        return HybridNMPC.for_participant(part, observer, model=model, **weights, **nmpc), observer  # type: ignore[arg-type]
    fes: Controller
    motor: Controller
    if cfg.controller == "switching-nmpc":
        fes = NMPC.for_participant(part, model=attached, observer=observer, **nmpc)  # type: ignore[arg-type]
        motor = HybridNMPC.for_participant(part, observer, model=model, motor_only=True, **nmpc)  # type: ignore[arg-type]
    else:
        feedforward = holding_stimulation(model, observer, part.stimulation.u_max)
        fes = PID.for_participant(part, dt=dt, feedforward=feedforward)
        motor = PID.for_motor(part.motor, model, dt=dt)
    predicts = cfg.controller == "switching-nmpc"
    return SwitchingController(fes, motor, observer, hybrid(part.motor), part.params.Ta, None, predicts), observer


def _metadata(
    cfg: RunConfig, part: Participant, protocol: Protocol, ctrl: Controller, observer: DisturbanceEKF | None
) -> dict[str, Any]:
    settings: dict[str, Any]
    if isinstance(ctrl, NMPC):  # the settings of the controller actually built
        settings = {
            "iterations": cfg.iterations,
            "step": cfg.step,
            "terminal": cfg.terminal,
            "preview": cfg.preview,
            "terminal_angle_deg": math.degrees(protocol.terminal_angle),
            "horizon": ctrl.ocp.N,
            "dt_s": ctrl.dt,
            "observer": cfg.observer,
            "fatigue_weight": ctrl.fatigue_weight,
            "states": ctrl.ocp.nx,
        }
    elif isinstance(ctrl, PID):
        settings = asdict(part.pid)
    elif isinstance(ctrl, SwitchingController):
        tracking = {"iterations": cfg.iterations, "step": cfg.step} if isinstance(ctrl.fes, NMPC) else asdict(part.pid)
        settings = {"law": asdict(ctrl.switcher.law), "fes": tracking, "motor": asdict(part.motor)}
    elif isinstance(ctrl, HybridNMPC):
        o = ctrl.ocp
        settings = {
            "iterations": cfg.iterations,
            "step": cfg.step,
            "motor_weight": o.motor_weight,
            "fatigue_weight": ctrl.fatigue_price,
            "horizon_fatigue_weight": o.fatigue_weight,
            "horizon": o.N,
            "dt_s": o.dt,
            "motor": asdict(o.motor),
        }
    else:
        assert isinstance(ctrl, LQR)
        settings = {"gain_angle_deg": None if ctrl.gain_angle is None else math.degrees(ctrl.gain_angle)}
    estimator = (
        {
            "velocity": "backward difference",
            "velocity_filter_s": cfg.velocity_filter_s,
            "activation": "activation equation integrated with the stimulation sent",
        }
        if observer is None
        else {
            "kind": f"extended Kalman filter ({observer.kind})",
            "disturbance": observer.disturbance,
            "measured_torque": observer.measured_torque,
            "noise": asdict(observer.noise),
        }
    )
    return {
        **common_metadata(cfg, part, protocol),
        "controller": cfg.controller,
        "controller_settings": settings,
        "estimator": estimator,
        "windows": {
            "transient": [list(w) for w in protocol.transient_windows],
            "steady": [list(w) for w in protocol.steady_windows],
            "current": list(protocol.current_window),
        },
        "load_kg": protocol.load_kg,
        **({"actuators": ["stim", "motor_Nm"]} if protocol.motor else {}),
    }


def _simulated_rig(cfg: RunConfig, part: Participant, proto: Protocol, dt: float) -> SimulatedRig:
    """The trial's in-process leg as a rig: the controller's current reaches a leg of another participant (a
    mismatch study) through that leg's own threshold and saturation."""
    truth = leg_participant(cfg, part)
    build = make_hybrid_plant if proto.motor else make_plant  # the hybrid machine: the leg with its knee motor
    leg = build(
        truth,
        cfg.plant,
        dt=dt,
        seed=cfg.seed,
        m_load=proto.load_kg,
        fatigue=proto.fatigue,
        disturbances=proto.disturbances,
    )
    if truth.stimulation == part.stimulation:  # the same current conversion: u passes as it is
        return SimulatedRig(leg)
    sent, felt = part.stimulation, truth.stimulation
    return SimulatedRig(leg, lambda u: felt.u_for_current(float(sent.current_mA(u))))


def _taps(cfg: RunConfig) -> list[Tap]:
    if not cfg.lsl:
        return []
    from ..runtime.taps import LslTap

    return [LslTap()]


def _run_trial(cfg: RunConfig, part: Participant, proto: Protocol, monitor: MonitorServer | None) -> TrialResult:
    dt = DT_S
    model = KneeModel(part.params.with_load(proto.load_kg))
    n = int(round(proto.duration_s / dt))
    ctrl, observer = _controller(cfg, part, model, proto, dt)
    ref = ReferenceTrajectory(model, ReferenceSchedule.from_degrees(proto.schedule_degrees()), dt, n, ctrl.horizon)
    # the reference checked and every compiled kernel loaded before a rig is connected (a network rig streams,
    # and watches, at once: a second of loading after the connection was a second of samples lost at the
    # session's start, and an unreachable reference is an error before anything opens)
    ctrl.set_reference(ref)  # (an offset-free NMPC checks its observer's augmented model at each angle)
    ctrl.warmup()
    if observer is not None:
        observer.warmup()
    with open_rig(
        cfg.rig_choice,
        part,
        dt=dt,
        simulated=lambda: _simulated_rig(cfg, part, proto, dt),
        realtime=cfg.realtime,
        realtime_priority=cfg.realtime_priority,
        spin_ms=cfg.rig_spin_ms,
        motor=proto.motor,
    ) as opened:
        trial = _Trial(cfg, part, proto, model, dt, opened, _metadata(cfg, part, proto, ctrl, observer))
        grant = trial.realtime_grant()
        try:
            rec = trial.run(trial.phases(ctrl, observer, ref, n, monitor))
        finally:
            if grant is not None:
                grant.release()
    handovers: list[tuple[float, str, float]] | None = None
    if isinstance(ctrl, SwitchingController):  # its hand-overs, for the metrics and the metadata
        handovers = [(h.t_s + trial.t_reg, h.to, h.fitness) for h in ctrl.switcher.handovers]
    return trial.result(rec, handovers)


class _Trial:
    """A closed-loop trial on its opened rig: its phases (the isometric tests around the regulation), how
    they ran, and the result."""

    def __init__(
        self,
        cfg: RunConfig,
        part: Participant,
        proto: Protocol,
        model: KneeModel,
        dt: float,
        opened: OpenRig,
        meta: dict[str, Any],
    ) -> None:
        self.cfg, self.part, self.proto, self.model, self.dt, self.opened = cfg, part, proto, model, dt, opened
        self.meta = meta | opened.metadata
        self.log: SessionLog | None = None
        self.t_reg = 0.0

    def phases(
        self,
        ctrl: Controller,
        observer: DisturbanceEKF | None,
        ref: ReferenceTrajectory,
        n: int,
        monitor: MonitorServer | None,
    ) -> list[SessionPhase]:
        """The regulation phase, between the isometric tests where the protocol has them."""
        cfg, part, dt = self.cfg, self.part, self.dt
        # the isometric tests' estimator, and the regulation's without an observer (an observer would read the
        # locked arm's torque as external)
        estimator = StateEstimator(self.model.params.Ta, dt, cfg.velocity_filter_s)
        u_limit = min(1.0, part.stimulation.u_max, self.opened.rig.u_max)  # the stricter of file and rig
        taps = _taps(cfg)
        stop_sources: tuple[Any, ...] = ()
        if monitor is not None:  # the page watches this session, and its STOP is one more stop source
            self.meta["monitor"] = monitor.describe()
            feed = monitor.begin(self.meta)
            taps.append(feed)
            stop_sources = (feed,)
        if cfg.log:  # its windows let `fesmpc log convert` compute the metrics; the motor's columns where it runs
            self.log = SessionLog(cfg.log, self.meta, columns=COLUMNS if self.proto.motor else STIMULATION_COLUMNS)
        regulation = SessionPhase(
            "regulation",
            ctrl,
            observer or estimator,
            ref,
            n,
            part.stimulation,
            setup=self._unlock if self.proto.isometric is not None else None,
            supervisor=Supervisor(SupervisorConfig(u_max=u_limit), dt=dt),
            fallback=PID.for_participant(part, dt=dt) if cfg.fallback == "pid" else None,
            motor_guard=MotorGuard(MotorLimits.for_motor(part.motor), dt) if self.proto.motor else None,
            log=self.log,
            taps=taps,
            options=SessionOptions(
                realtime=self.opened.realtime,
                sync_to_rig=self.opened.sync_to_rig,
                stop_file=None if cfg.stop_file is None else Path(cfg.stop_file),
                stop_sources=stop_sources,
            ),
        )
        iso = self.proto.isometric
        if iso is None:
            return [regulation]
        off = ReferenceTrajectory(
            self.model, ReferenceSchedule(((0.0, None),)), dt, int(round(max(iso.pre_s, iso.post_s) / dt)), 0
        )
        hold = ConstantStimulation(iso.stimulation, dt)

        def isometric(name: str, seconds: float) -> SessionPhase:
            return SessionPhase(
                name, hold, estimator, off, int(round(seconds / dt)), part.stimulation, setup=self._lock
            )

        return [isometric("isometric before", iso.pre_s), regulation, isometric("isometric after", iso.post_s)]

    def _lock(self) -> None:
        assert self.opened.leg is not None and self.proto.isometric is not None  # isometric: the simulated leg
        self.opened.leg.lock(self.proto.isometric.angle)

    def _unlock(self) -> None:
        assert self.opened.leg is not None
        self.opened.leg.unlock()
        self.t_reg = self.opened.leg.t

    def realtime_grant(self) -> RealtimeGrant | None:
        """Real-time scheduling for the loop's thread, where asked or where the rig's I/O thread has it (the
        caller releases it); what was granted, the loop's first, is in the metadata."""
        if not (self.cfg.realtime_priority or self.opened.grants):
            return None
        from ..priority import request_realtime

        grant = request_realtime()
        self.meta["realtime_priority"] = [g.to_dict() for g in (grant, *self.opened.grants)]
        return grant

    def run(self, phases: list[SessionPhase]) -> PhasesRecord:
        """Run the phases; the regulation's log is closed even if it never ran."""
        try:
            rec = run_phases(self.opened.rig, phases)
        finally:
            if self.log is not None:  # a phase before the regulation stopped the trial: the log says so
                self.log.close({"stop_reason": "stopped before the regulation", "completed": False, "samples": 0})
        if self.opened.summary is not None:
            self.meta["rig_io"] = self.opened.summary()
        return rec

    def result(self, rec: PhasesRecord, handovers: list[tuple[float, str, float]] | None = None) -> TrialResult:
        """The trial's result: the regulation's series, the isometric tests' where they ran; the switcher's
        hand-overs ``(t [s], to, fitness)``, if any, in its metrics and metadata."""
        iso = self.proto.isometric
        records = rec.records
        reg_index = 0 if iso is None else 1
        pre = records[0].series if iso is not None else None
        series = records[reg_index].series if len(records) > reg_index else None
        post = records[2].series if iso is not None and len(records) > 2 else None
        self.meta["stop_reason"] = rec.stop_reason
        self.meta["timing"] = records[reg_index].timing if series is not None else {}
        if series is None:  # stopped before the regulation: an empty one
            from ..results import TimeSeries

            series = TimeSeries.empty()
        metrics = compute_metrics(
            series,
            self.proto.transient_windows,
            self.proto.steady_windows,
            self.proto.current_window,
            pre=pre,
            post=post,
            dt=self.dt,
            handovers=None if handovers is None else [(t, to) for t, to, _ in handovers],
        )
        if handovers is not None:
            self.meta["handovers"] = [{"t_s": t, "to": to, "fitness": f} for t, to, f in handovers]
        if iso is not None:
            self.meta["isometric"] = asdict(iso) | {"angle_deg": math.degrees(iso.angle)}
            self.meta["regulation_starts_after_s"] = self.t_reg
        return TrialResult(series, metrics, self.meta, pre, post, [e.to_dict() for e in rec.events])
