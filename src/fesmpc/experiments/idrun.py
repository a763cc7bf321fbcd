"""Running an identification test through the session loop, phase by phase, on the simulated leg or a rig.

Each phase is one run of the same loop the controllers use (safety supervisor, log format, rig), with an
open-loop schedule in place of the controller. Currents go to the loop in a linear scale from 0 mA
(``u = I / I_max_mA``, :func:`current_scale`) because the tests send currents below the participant file's
threshold, which the file's own ``u`` cannot express; the participant's current limit is unchanged. The time
series of the phases are joined into one; the metadata's ``identification`` table says where each phase
starts and ends, how the arm was set up, and the sensors' noise, which is what the fit needs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import fields, replace
from pathlib import Path

import numpy as np

from ..control.defaults import DT_S, HORIZON
from ..control.open_loop import OpenLoopStimulation
from ..control.reference import ReferenceSchedule, ReferenceTrajectory
from ..errors import InputError
from ..estimation import StateEstimator
from ..model import KneeModel, Participant, Stimulation
from ..plant import make_plant
from ..results import Metrics, TimeSeries, TrialResult
from ..results.metrics import rms_current_mA, step_time_stats_us
from ..runtime.loop import SessionOptions, run_session
from ..runtime.rig import SimulatedRig
from ..runtime.safety import Supervisor, SupervisorConfig
from .idprotocols import TESTS, IdentificationProtocol, Phase
from .provenance import common_metadata, leg_participant

__all__ = ["run_identification", "current_scale", "Operator", "join_series", "noise_seed", "check_rig"]

#: Asked before each phase on a rig (the experimenter locks the arm, lifts the leg...): ``(index, phase)``.
Operator = Callable[[int, Phase], None]


def current_scale(participant: Participant) -> Stimulation:
    """The loop's current conversion for identification tests: ``I = u I_max_mA`` from 0 mA, with the
    participant's limit, pulse frequency and width.

    Parameters
    ----------
    participant : Participant
        Whose limit.
    """
    s = participant.stimulation
    return Stimulation(
        I_thr_mA=0.0,
        I_sat_mA=s.I_max_mA,
        I_max_mA=s.I_max_mA,
        frequency_Hz=s.frequency_Hz,
        pulse_width_us=s.pulse_width_us,
    )


def join_series(parts: list[TimeSeries]) -> TimeSeries:
    """The phases' series as one, in order.

    Parameters
    ----------
    parts : list of TimeSeries
        Series of consecutive phases.
    """
    if not parts:
        return TimeSeries.empty()
    return TimeSeries(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(TimeSeries)})


def noise_seed(seed: int, test: str) -> int:
    """Seed of the simulated sensors' noise in a test: the same leg (``seed``) in every test of a battery,
    but noise that differs from test to test.

    Parameters
    ----------
    seed : int
        The trial's seed.
    test : str
        Which test (one of :data:`~fesmpc.experiments.idprotocols.TESTS`).
    """
    return int(np.random.SeedSequence([seed, TESTS.index(test) + 1]).generate_state(1)[0])


def _setup_leg(leg, phase: Phase) -> None:
    if phase.setup == "locked":
        leg.lock(phase.angle)
    elif phase.setup == "release":  # lifted to the angle, then let go at rest
        leg.lock(phase.angle)
        leg.unlock(to_rest=False)
    elif leg.locked_angle is not None:  # free after a locked phase: the experimenter lowers the leg
        leg.unlock(to_rest=True)


def check_rig(cfg, protocols: list[IdentificationProtocol], part: Participant) -> None:
    """Refuse, before anything is opened or stimulated, what a rig cannot do for these tests: the UDP rig (its
    protocol carries normalised stimulation in the rig's own participant range, not mA from 0), a locked test
    without a ``[torque]`` sensor, a schedule above the rig file's own current limit, and the options the
    identification runner does not support (the crash-safe log, LSL).

    Parameters
    ----------
    cfg : RunConfig
        The trial settings.
    protocols : list of IdentificationProtocol
        The tests to run.
    part : Participant
        Whose current limit.
    """
    if cfg.log or cfg.lsl:
        raise InputError(
            "identification tests do not write the crash-safe session log or LSL streams yet "
            "(each test's folder holds its data); leave out --log / --lsl"
        )
    if cfg.rig is None:
        return
    if cfg.rig.startswith("udp://"):
        raise InputError(
            "identification tests need currents in mA from 0, which the UDP rig protocol (normalised "
            "stimulation in the rig's own participant range) cannot carry; use a rig file (--rig RIG.toml)"
        )
    from ..devices.rigfile import load_rig_file

    rig_file = load_rig_file(cfg.rig)
    rig_file.require_angle()
    limit = part.stimulation.I_max_mA
    rig_limit = rig_file.stimulator.limit_mA
    for proto in protocols:
        if proto.locked and rig_file.torque is None:
            raise InputError(
                f"test {proto.test!r} measures isometric torque, but rig file {cfg.rig} has no [torque] sensor"
            )
        top = max((c.max(initial=0.0) for c in proto.currents_mA(part, DT_S)), default=0.0)
        if rig_limit is not None and top > min(limit, rig_limit) + 1e-9:
            raise InputError(
                f"test {proto.test!r} sends up to {top:g} mA, above rig file {cfg.rig}'s limit "
                f"{rig_limit:g} mA (refused, not clipped: lower the participant's I_max_mA)"
            )


def _simulated(cfg, truth: Participant, proto: IdentificationProtocol, scale: Stimulation, dt: float):
    """The in-process simulated leg of ``truth`` as a rig, and the leg."""
    leg = make_plant(
        truth,
        cfg.plant,
        dt=dt,
        seed=cfg.seed,
        fatigue=proto.fatigue,
        encoder_counts=cfg.encoder_counts,
        torque_noise_Nm=cfg.torque_noise_Nm,
        noise_seed=noise_seed(cfg.seed, proto.test),
    )
    felt = truth.stimulation
    return SimulatedRig(leg, lambda u: felt.u_for_current(float(scale.current_mA(u)))), leg


def _hardware(cfg, part: Participant, scale: Stimulation):
    """The hardware rig of a test, started."""
    from ..devices.rigfile import load_rig_file
    from ..runtime.hardware import open_hardware_rig

    rig_file = load_rig_file(cfg.rig)
    hw = open_hardware_rig(
        rig_file,
        replace(part, stimulation=scale),
        realtime_priority=cfg.realtime_priority or rig_file.realtime.priority,
    )
    try:
        hw.start()
    except BaseException:
        hw.close()
        raise
    return hw


class _BetweenPhases:
    """A hardware rig across the phases of one test: the end of a phase's session sets zero current and waits
    for the device to acknowledge it, instead of the stop that ends the rig; if the zero is not acknowledged,
    the rig is stopped and closed (and the next phase faults). :meth:`close` is the real stop."""

    def __init__(self, hw) -> None:
        self.hw = hw
        self.u_max = hw.u_max
        self.events = hw.events

    def read(self):
        return self.hw.read()

    def write(self, u: float) -> None:
        self.hw.write(u)

    @property
    def stimulating(self) -> bool:
        return self.hw.stimulating

    def stop_stimulation(self) -> None:
        io = self.hw.stimulator
        io.stop_now()
        self.hw.stimulating = False
        if not io.wait_off():
            self.hw.events.append(
                {"kind": "stop_not_acknowledged", "detail": "zero current after a phase not acknowledged: rig stopped"}
            )
            self.hw.close()

    def true_state(self) -> None:
        return None

    def warmup(self) -> None:
        """Nothing to load."""

    def close(self) -> None:
        self.hw.close()


def _metadata(
    cfg, part: Participant, truth: Participant, proto: IdentificationProtocol, leg, bounds: list[dict]
) -> dict:
    sensors = {}
    if leg is not None:
        c = leg.config
        sensors = {
            "encoder_counts": c.encoder_counts,
            "noise_deg": c.noise_deg,
            "torque_noise_Nm": c.torque_noise_Nm,
            "delay_s": c.delay_s,
        }
    return {
        **common_metadata(cfg, part, proto),
        "plant_participant_source": truth.name if truth.source == "built-in" else truth.source,
        "controller": "open-loop",
        "identification": {
            "test": proto.test,
            "phases": bounds,
            "sensors": sensors,
            "current_scale": "u = I / I_max_mA",
        },
        "windows": {"transient": [], "steady": [], "current": [0.0, bounds[-1]["end_s"] if bounds else 0.0]},
    }


def run_identification(
    cfg, part: Participant, proto: IdentificationProtocol, operator: Operator | None = None
) -> TrialResult:
    """Run an identification test and return its trial (all phases in one series).

    Parameters
    ----------
    cfg : RunConfig
        Plant or rig, seed, sensor noise, real-time pacing, log, stop file.
    part : Participant
        Whose current limit (and, for ``random`` schedules, current range).
    proto : IdentificationProtocol
        The test.
    operator : callable, optional
        Called as ``operator(index, phase)`` before each phase on a rig, to have the experimenter set the arm
        up (lock it, lift the leg); on the simulated leg the setup is done in software.
    """
    dt = DT_S
    proto.check_for(part, dt)
    check_rig(cfg, [proto], part)
    if cfg.rig is not None and operator is None:
        raise InputError(
            "an identification test on a rig needs the experimenter: give an operator (the command "
            "line asks before each phase)"
        )
    scale = current_scale(part)
    currents = proto.currents_mA(part, dt)
    estimator = StateEstimator(part.params.Ta, dt, cfg.velocity_filter_s)
    options = SessionOptions(
        realtime=bool(cfg.realtime or cfg.rig), stop_file=None if cfg.stop_file is None else Path(cfg.stop_file)
    )
    off = ReferenceTrajectory(
        KneeModel(part.params), ReferenceSchedule(((0.0, None),)), dt, max(c.size for c in currents), HORIZON
    )
    truth = leg_participant(cfg, part)
    leg = None
    if cfg.rig is None:
        rig, leg = _simulated(cfg, truth, proto, scale, dt)
    else:
        rig = _BetweenPhases(_hardware(cfg, part, scale))
    parts, events, bounds, stop_reason, timing = [], [], [], "completed", []
    t = 0.0
    try:
        for i, (phase, amps) in enumerate(zip(proto.phases, currents)):
            if leg is not None:
                _setup_leg(leg, phase)
            else:
                operator(i, phase)  # the experimenter sets the arm up, the device at zero current
            supervisor = Supervisor(SupervisorConfig(u_max=min(1.0, getattr(rig, "u_max", 1.0))), dt=dt)
            rec = run_session(
                rig,
                estimator,
                OpenLoopStimulation(amps / scale.I_max_mA, dt),
                off,
                amps.size,
                scale,
                supervisor=supervisor,
                options=options,
                t_offset=t,
            )
            parts.append(rec.series)
            events += [e.to_dict() for e in rec.events]
            # the phase spans its schedule on the sampling grid (a real-time loop that skipped a late sample has
            # a gap in its rows, which the fit refuses rather than misplace)
            n = amps.size if rec.completed else (round((rec.series.t[-1] - t) / dt) + 1 if len(rec.series) else 0)
            bounds.append(
                {
                    "index": i,
                    "setup": phase.setup,
                    "angle_deg": None if phase.angle is None else math.degrees(phase.angle),
                    "start_s": t,
                    "end_s": t + n * dt,
                }
            )
            t += n * dt
            timing.append(rec.timing)
            if not rec.completed:
                stop_reason = rec.stop_reason
                break
    finally:
        if leg is None:
            seen = len(rig.events)
            rig.close()  # the stop command, acknowledgement awaited, port closed
            events += [{"t": t, **e} for e in rig.events[seen:]]  # what the stop itself reported
    series = join_series(parts)
    meta = _metadata(cfg, part, truth, proto, leg, bounds)
    meta["stop_reason"] = stop_reason
    meta["timing"] = timing[-1] if len(timing) == 1 else {"phases": timing}
    metrics = Metrics([], [], rms_current_mA(series, (0.0, t)), step_time_stats_us(series))
    return TrialResult(series, metrics, meta, None, None, events)
