"""Running a protocol: one call, one :class:`~fesmpc.results.TrialResult` (in the spirit of ``solve_ivp``)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Literal

from ..control.base import Controller
from ..control.constant import ConstantStimulation
from ..control.defaults import DT_S, HORIZON
from ..control.lqr import LQR
from ..control.nmpc import NMPC
from ..control.pid import PID
from ..control.reference import ReferenceSchedule, ReferenceTrajectory
from ..errors import InputError
from ..estimation import OBSERVERS, DisturbanceEKF, StateEstimator
from ..model import KneeModel, Participant, load_participant
from ..plant import make_plant
from ..results import TrialResult
from ..results.metrics import compute_metrics
from ..runtime.loop import run_session
from ..runtime.rig import SimulatedRig
from ..runtime.safety import Supervisor, SupervisorConfig
from .protocols import Protocol, load_protocol
from .provenance import common_metadata, leg_participant

__all__ = ["RunConfig", "run", "run_protocol", "CONTROLLERS", "PLANTS"]

CONTROLLERS = ("nmpc", "pid", "lqr")
PLANTS = ("exact", "virtual")


@dataclass(frozen=True)
class RunConfig:
    """Settings of one trial (what ``fesmpc run`` parses into).

    Attributes
    ----------
    protocol : str
        Built-in protocol name or path to a protocol file.
    participant : str
        Built-in participant name or path to a participant file.
    plant : {"exact", "virtual"}
        The controller's own model with an ideal sensor, or the virtual participant.
    controller : {"nmpc", "pid", "lqr"}
        Feedback law.
    iterations : int
        NMPC gradient iterations per step.
    step : {"adaptive", "bb", "newton"}
        NMPC step rule (adaptive: the chapter's; newton: projected Gauss-Newton).
    terminal : {"fixed", "per_reference"}
        NMPC terminal weight: the protocol's terminal angle (the chapter: 40 deg), or per reference.
    preview : bool
        NMPC sees the reference schedule over its horizon (False: the current reference held, the chapter).
    rig : str or None
        ``udp://HOST:PORT``: drive a network rig (e.g. ``fesmpc rig-sim``); a path to a rig file: drive its
        stimulator and sensors (see :mod:`fesmpc.devices.rigfile`); None: the in-process simulated leg.
    rig_spin_ms : float
        With a network rig: poll the socket instead of sleeping for up to this long after each sample is due
        [ms], in [0, 5) (0: always sleep; see ``spin_s`` of :class:`~fesmpc.runtime.udp.UdpRig`).
    realtime : bool
        Pace the loop at 100 Hz in real time (always on with a network rig).
    log : str or None
        Crash-safe session log of the regulation phase.
    stop_file : str or None
        The session stops, stimulation off, when this file appears.
    fallback : {"none", "pid"}
        Controller that takes over if the main one fails (none: the session stops).
    lsl : bool
        Publish every sample and event as Lab Streaming Layer streams (:class:`~fesmpc.runtime.taps.LslTap`).
    plant_participant : str, Participant or None
        The simulated leg follows this participant (built-in name, file, or a :class:`Participant`) while the
        controller uses ``participant``: a model-mismatch study (None: the same participant).
    encoder_counts : int or None
        The simulated leg's encoder resolution [counts/rev] (None: the plant kind's own: ideal for ``exact``).
    torque_noise_Nm : float
        Standard deviation of the simulated load cell's white noise [N m] (isometric tests).
    realtime_priority : bool
        Run the loop (and a hardware rig's I/O thread) under ``SCHED_FIFO`` with locked memory where allowed
        (:func:`~fesmpc.priority.request_realtime`); what was in force is in the metadata.
    seed : int
        Seed of the virtual participant (parameter errors, noise).
    velocity_filter_s : float or None
        Low-pass time constant of the velocity estimate [s] (None: plain discrete derivative).
    observer : {"none", "offset", "fatigue"}
        NMPC only: the chapter's estimator (none), or an extended Kalman filter of a torque offset (offset-free
        NMPC) or of the fitness and a torque offset (fatigue-aware NMPC); see :mod:`fesmpc.estimation.ekf`.
    fatigue_weight : float or None
        With the fatigue observer: weight on the predicted loss of fitness over the horizon [J per unit of
        fitness] (None: 0, track only).
    """

    protocol: str = "regulation"
    participant: str = "P1"
    plant: Literal["exact", "virtual"] = "exact"
    controller: Literal["nmpc", "pid", "lqr"] = "nmpc"
    iterations: int = 5
    step: Literal["adaptive", "bb", "newton"] = "adaptive"
    terminal: Literal["fixed", "per_reference"] = "fixed"
    seed: int = 0
    velocity_filter_s: float | None = 0.02
    preview: bool = False
    rig: str | None = None
    rig_spin_ms: float = 0.8
    realtime: bool = False
    log: str | None = None
    stop_file: str | None = None
    fallback: Literal["none", "pid"] = "none"
    lsl: bool = False
    realtime_priority: bool = False
    plant_participant: str | Participant | None = None
    encoder_counts: int | None = None
    torque_noise_Nm: float = 0.0
    observer: Literal["none", "offset", "fatigue"] = "none"
    fatigue_weight: float | None = None

    def __post_init__(self) -> None:
        if self.observer not in OBSERVERS:
            raise InputError(f"`observer` must be one of {', '.join(OBSERVERS)}, got {self.observer!r}")
        if self.observer != "none" and self.controller != "nmpc":
            raise InputError(
                f"the {self.observer} observer feeds the NMPC; controller {self.controller!r} uses the "
                "chapter's estimator (drop --observer or use --controller nmpc)"
            )
        if self.fatigue_weight is not None and self.observer != "fatigue":
            raise InputError("`fatigue_weight` needs the fatigue observer (--observer fatigue)")
        if self.fatigue_weight is not None and not (
            isinstance(self.fatigue_weight, (int, float))
            and math.isfinite(self.fatigue_weight)
            and self.fatigue_weight >= 0
        ):
            raise InputError(f"`fatigue_weight` must be a finite number >= 0, got {self.fatigue_weight!r}")
        if self.fallback not in ("none", "pid"):
            raise InputError(f"`fallback` must be 'none' or 'pid', got {self.fallback!r}")
        if self.plant not in PLANTS:
            raise InputError(f"`plant` must be one of {', '.join(PLANTS)}, got {self.plant!r}")
        if self.controller not in CONTROLLERS:
            raise InputError(f"`controller` must be one of {', '.join(CONTROLLERS)}, got {self.controller!r}")
        if (
            isinstance(self.iterations, bool)
            or not isinstance(self.iterations, int)
            or not 1 <= self.iterations <= 1000
        ):
            raise InputError(f"`iterations` must be an integer in [1, 1000], got {self.iterations!r}")
        if not (isinstance(self.rig_spin_ms, (int, float)) and 0.0 <= self.rig_spin_ms < 5.0):
            raise InputError(
                f"`rig_spin_ms` must be in [0, 5) ms (below half the 10 ms period), got {self.rig_spin_ms!r}"
            )
        if self.plant_participant is not None and self.rig is not None:
            raise InputError("`plant_participant` sets the simulated leg; a rig has a real one (drop one of them)")
        if self.encoder_counts is not None and not (isinstance(self.encoder_counts, int) and self.encoder_counts >= 16):
            raise InputError(f"`encoder_counts` must be an integer >= 16 counts/rev, got {self.encoder_counts!r}")
        if not (isinstance(self.torque_noise_Nm, (int, float)) and 0.0 <= self.torque_noise_Nm <= 20.0):
            raise InputError(f"`torque_noise_Nm` must be in [0, 20] N m, got {self.torque_noise_Nm!r}")
        if (self.encoder_counts is not None or self.torque_noise_Nm) and self.rig is not None:
            raise InputError(
                "`encoder_counts` and `torque_noise_Nm` set the simulated leg's sensors; a rig has real ones"
            )
        if not isinstance(self.seed, int) or self.seed < 0:
            raise InputError(f"`seed` must be a non-negative integer, got {self.seed!r}")


def _controller(cfg: RunConfig, part: Participant, model: KneeModel, protocol: Protocol, dt: float):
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
    return LQR.for_participant(part, model=model, dt=dt), None


def _metadata(
    cfg: RunConfig, part: Participant, protocol: Protocol, ctrl: Controller, observer: DisturbanceEKF | None
) -> dict:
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
    else:
        settings = {"gain_angle_deg": None if ctrl.gain_angle is None else math.degrees(ctrl.gain_angle)}
    return {
        **common_metadata(cfg, part, protocol),
        "controller": cfg.controller,
        "controller_settings": settings,
        "estimator": (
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
        ),
        "windows": {
            "transient": [list(w) for w in protocol.transient_windows],
            "steady": [list(w) for w in protocol.steady_windows],
            "current": list(protocol.current_window),
        },
        "load_kg": protocol.load_kg,
    }


def run_protocol(
    protocol: str | Protocol,
    participant: str | Participant,
    *,
    plant: Literal["exact", "virtual"] = "exact",
    controller: Literal["nmpc", "pid", "lqr"] = "nmpc",
    iterations: int = 5,
    step: Literal["adaptive", "bb", "newton"] = "adaptive",
    terminal: Literal["fixed", "per_reference"] = "fixed",
    seed: int = 0,
    velocity_filter_s: float | None = 0.02,
    preview: bool = False,
    plant_participant: str | Participant | None = None,
    observer: Literal["none", "offset", "fatigue"] = "none",
    fatigue_weight: float | None = None,
) -> TrialResult:
    """Run one protocol in simulation and return its :class:`~fesmpc.results.TrialResult`.

    Parameters
    ----------
    protocol : str or Protocol
        Built-in name, path to a protocol file, or a :class:`Protocol`.
    participant : str or Participant
        Built-in name, path to a participant file, or a :class:`Participant`.
    plant : {"exact", "virtual"}
        The controller's own model with an ideal sensor, or the virtual participant.
    controller : {"nmpc", "pid", "lqr"}
        Feedback law.
    iterations : int
        NMPC gradient iterations per 10 ms step.
    step : {"adaptive", "bb", "newton"}
        NMPC step rule (adaptive: the chapter's; newton: projected Gauss-Newton).
    terminal : {"fixed", "per_reference"}
        NMPC terminal weight: the protocol's terminal angle, or re-linearised per reference.
    seed : int
        Seed of the virtual participant.
    velocity_filter_s : float or None
        Low-pass time constant of the velocity estimate [s].
    preview : bool
        Let the NMPC see reference changes over its horizon.
    plant_participant : str, Participant or None
        The simulated leg follows this participant (built-in name, file or object): a model-mismatch study.
    observer : {"none", "offset", "fatigue"}
        NMPC only: the chapter's estimator, or the offset-free / fatigue-aware NMPC's observer.
    fatigue_weight : float or None
        With the fatigue observer: weight on the predicted loss of fitness [J per unit of fitness].
    """
    proto = protocol if isinstance(protocol, Protocol) else load_protocol(protocol)
    part = participant if isinstance(participant, Participant) else load_participant(participant)
    cfg = RunConfig(
        proto.name,
        part.name,
        plant,
        controller,
        iterations,
        step,
        terminal,
        seed,
        velocity_filter_s,
        preview,
        plant_participant=plant_participant,
        observer=observer,
        fatigue_weight=fatigue_weight,
    )
    return _run(cfg, part, proto)


def run(cfg: RunConfig, *, operator=None, monitor=None) -> TrialResult:
    """Run the trial described by ``cfg`` (on the in-process leg, or on a network rig).

    Parameters
    ----------
    cfg : RunConfig
        The trial.
    operator : callable, optional
        For an identification test on a rig: asked ``operator(index, phase)`` before each phase, to have the
        experimenter set the arm up (see :func:`~fesmpc.experiments.idrun.run_identification`).
    monitor : MonitorServer, optional
        A started live monitor (:class:`~fesmpc.runtime.monitor.MonitorServer`): the session is streamed to
        its page, and its STOP button is one more stop source (an :class:`~fesmpc.runtime.loop.EmergencyStop`
        with the reason ``"stopped from the monitor"``). Ending it (:meth:`~fesmpc.runtime.monitor.MonitorServer.end`,
        with the result folder) is the caller's.
    """
    return _run(cfg, load_participant(cfg.participant), load_protocol(cfg.protocol), operator, monitor)


def _session_options(cfg: RunConfig, rig_kind: str, stop_sources: tuple = ()):
    from pathlib import Path

    from ..runtime.loop import SessionOptions

    return SessionOptions(
        realtime=cfg.realtime or rig_kind != "simulated",
        sync_to_rig=rig_kind == "udp",
        stop_file=Path(cfg.stop_file) if cfg.stop_file else None,
        stop_sources=stop_sources,
    )


def _open_rig(cfg: RunConfig, part: Participant, proto: Protocol, dt: float, grants: list) -> tuple:
    """The rig of a trial: ``(rig, leg, kind)``, kind ``"simulated"`` (the in-process leg, returned as ``leg``),
    ``"udp"`` (a network rig, which paces the loop) or ``"hardware"`` (a rig file: stimulator and sensors,
    started here)."""
    if cfg.rig is None:
        truth = leg_participant(cfg, part)
        leg = make_plant(
            truth,
            cfg.plant,
            dt=dt,
            seed=cfg.seed,
            m_load=proto.load_kg,
            fatigue=proto.fatigue,
            disturbances=proto.disturbances,
        )
        if truth.stimulation == part.stimulation:  # the same current conversion: u passes as it is
            return SimulatedRig(leg), leg, "simulated"
        # the controller's current reaches a muscle with its own threshold and saturation
        sent, felt = part.stimulation, truth.stimulation
        return SimulatedRig(leg, lambda u: felt.u_for_current(float(sent.current_mA(u)))), leg, "simulated"
    if proto.isometric is not None:
        raise InputError(
            f"protocol {proto.name!r} has isometric tests, which need the in-process simulated "
            "leg (locking the arm); run its regulation part as a protocol of its own on the rig"
        )
    if cfg.rig.startswith("udp://"):
        from ..runtime.udp import UdpRig

        # the rig paces the loop: read waits for its next sample
        rig = UdpRig(cfg.rig, dt=dt, read_timeout_s=1.5 * dt, spin_s=cfg.rig_spin_ms * 1e-3)
        if rig.participant_name and rig.participant_name != part.name:
            rig.close()
            raise InputError(
                f"the rig at {cfg.rig} is set up for participant {rig.participant_name!r}, "
                f"but this session is for {part.name!r}"
            )
        return rig, None, "udp"
    from ..devices.rigfile import load_rig_file
    from ..runtime.hardware import open_hardware_rig

    rig_file = load_rig_file(cfg.rig)
    hw = open_hardware_rig(
        rig_file, part, realtime_priority=cfg.realtime_priority or rig_file.realtime.priority, grants=grants
    )
    hw.start()
    return hw, None, "hardware"


def _taps(cfg: RunConfig) -> list:
    if not cfg.lsl:
        return []
    from ..runtime.taps import LslTap

    return [LslTap()]


def _run(cfg: RunConfig, part: Participant, proto, operator=None, monitor=None) -> TrialResult:
    if not isinstance(proto, Protocol):  # an identification test: open loop, phase by phase
        if monitor is not None:
            raise InputError(
                "the live monitor does not show identification tests yet (each test's folder holds "
                "its data); leave out --monitor"
            )
        from .idrun import run_identification

        return run_identification(cfg, part, proto, operator)
    if cfg.encoder_counts is not None or cfg.torque_noise_Nm:
        raise InputError("`encoder_counts` and `torque_noise_Nm` apply to identification tests only")
    proto.check_for(part)
    dt = DT_S
    model = KneeModel(part.params.with_load(proto.load_kg))
    n = int(round(proto.duration_s / dt))
    ref = ReferenceTrajectory(model, ReferenceSchedule.from_degrees(proto.schedule_degrees()), dt, n, HORIZON)
    grants: list = []
    ctrl, observer = _controller(cfg, part, model, proto, dt)
    ctrl.warmup()  # compiled code loaded before a rig is connected (a network rig streams, and watches, at once)
    rig, leg, rig_kind = _open_rig(cfg, part, proto, dt, grants)
    try:
        return _run_on(cfg, part, proto, model, ref, n, dt, rig, leg, rig_kind, grants, ctrl, observer, monitor)
    finally:
        if rig_kind != "simulated":
            rig.close()


def _run_on(
    cfg: RunConfig,
    part: Participant,
    proto: Protocol,
    model: KneeModel,
    ref: ReferenceTrajectory,
    n: int,
    dt: float,
    rig,
    leg,
    rig_kind: str,
    grants: list,
    ctrl,
    observer,
    monitor=None,
) -> TrialResult:
    fallback = PID.for_participant(part, dt=dt) if cfg.fallback == "pid" else None
    u_limit = min(1.0, part.stimulation.u_max, getattr(rig, "u_max", 1.0))  # the stricter of file and rig
    supervisor = Supervisor(SupervisorConfig(u_max=u_limit), dt=dt)
    estimator = StateEstimator(model.params.Ta, dt, cfg.velocity_filter_s)  # the isometric tests' (and the
    events = []  # regulation's, without an observer: the observer would read the locked arm's torque as external)
    pre = post = None
    t_reg = 0.0
    if proto.isometric is not None:
        iso = proto.isometric
        off = ReferenceTrajectory(
            model, ReferenceSchedule(((0.0, None),)), dt, int(round(max(iso.pre_s, iso.post_s) / dt)), HORIZON
        )
        leg.lock(iso.angle)
        rec = run_session(
            rig, estimator, ConstantStimulation(iso.stimulation, dt), off, int(round(iso.pre_s / dt)), part.stimulation
        )
        pre, events = rec.series, events + rec.events
        leg.unlock()
        t_reg = leg.t
    meta = _metadata(cfg, part, proto, ctrl, observer)
    if rig_kind == "hardware":
        meta["rig_devices"] = rig.metadata()  # the stimulator's own period beside the control period
        meta["control_period_s"] = dt
    taps = _taps(cfg)
    stop_sources: tuple = ()
    if monitor is not None:  # the page watches this session, and its STOP is one more stop source
        meta["monitor"] = monitor.describe()
        feed = monitor.begin(meta)
        taps.append(feed)
        stop_sources = (feed,)
    options = _session_options(cfg, rig_kind, stop_sources)
    loop_grant = None
    if cfg.realtime_priority or grants:  # asked for, or by the rig file ([realtime]: the I/O thread has it)
        from ..priority import request_realtime

        loop_grant = request_realtime()
        grants.insert(0, loop_grant)
    if grants:
        meta["realtime_priority"] = [g.to_dict() for g in grants]
    log = None
    if cfg.log:
        from ..runtime.log import SessionLog

        log = SessionLog(cfg.log, meta)  # its windows let `fesmpc log convert` compute the metrics
    try:
        rec = run_session(
            rig,
            observer or estimator,
            ctrl,
            ref,
            n,
            part.stimulation,
            supervisor=supervisor,
            fallback=fallback,
            log=log,
            options=options,
            taps=taps,
        )
    finally:
        if loop_grant is not None:
            loop_grant.release()
    series = rec.series
    events += rec.events
    meta["stop_reason"] = rec.stop_reason
    meta["timing"] = rec.timing
    if rig_kind == "hardware":
        meta["rig_io"] = rig.io_summary()
    if proto.isometric is not None:
        iso = proto.isometric
        leg.lock(iso.angle)
        rec2 = run_session(
            rig, estimator, ConstantStimulation(iso.stimulation, dt), off, int(round(iso.post_s / dt)), part.stimulation
        )
        post, events = rec2.series, events + rec2.events
    metrics = compute_metrics(
        series, proto.transient_windows, proto.steady_windows, proto.current_window, pre=pre, post=post, dt=dt
    )
    if proto.isometric is not None:
        meta["isometric"] = asdict(proto.isometric) | {"angle_deg": math.degrees(proto.isometric.angle)}
        meta["regulation_starts_after_s"] = t_reg
    return TrialResult(series, metrics, meta, pre, post, [e.to_dict() for e in events])
