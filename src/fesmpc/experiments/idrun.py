"""Running an identification test through the session loop, phase by phase, on the simulated leg or a rig.

Each phase is one run of the same loop the controllers use (safety supervisor, log format, rig), with an
open-loop schedule in place of the controller, run by the trials' one phase runner
(:func:`~fesmpc.experiments.phases.run_phases`: a phase that stops ends the test, nothing after it is
stimulated). Currents go to the loop in a linear scale from 0 mA
(``u = I / I_max_mA``, :func:`current_scale`) because the tests send currents below the participant file's
threshold, which the file's own ``u`` cannot express; the participant's current limit is unchanged. The time
series of the phases are joined into one; the metadata's ``identification`` table says where each phase
starts and ends, how the arm was set up, and the sensors' noise, which is what the fit needs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..control.open_loop import OpenLoopStimulation
from ..control.reference import ReferenceSchedule, ReferenceTrajectory
from ..defaults import DT_S
from ..errors import InputError
from ..estimation import StateEstimator
from ..model import KneeModel, Participant, Stimulation
from ..plant import SimulatedLeg, make_plant
from ..results import Metrics, TimeSeries, TrialResult
from ..results.metrics import rms_current_mA, step_time_stats_us
from ..runtime.loop import SessionOptions
from ..runtime.rig import SimulatedRig
from ..runtime.rig_choice import OpenRig, RigFileChoice, UdpRigChoice, open_rig
from ..runtime.safety import Supervisor, SupervisorConfig
from .config import RunConfig
from .idprotocols import TESTS, IdentificationProtocol, Phase
from .operator import Operator, top_currents
from .phases import PhasesRecord, SessionPhase, run_phases
from .provenance import common_metadata, leg_participant

__all__ = ["run_identification", "current_scale", "join_series", "noise_seed", "check_identification"]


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


def _setup_leg(leg: SimulatedLeg, phase: Phase) -> None:
    if phase.setup in ("locked", "release"):
        assert phase.angle is not None  # a locked or released phase has its angle (the protocol file's checks)
        leg.lock(phase.angle)
        if phase.setup == "release":  # lifted to the angle, then let go at rest
            leg.unlock(to_rest=False)
    elif leg.locked_angle is not None:  # free after a locked phase: the experimenter lowers the leg
        leg.unlock(to_rest=True)


def check_identification(
    cfg: RunConfig,
    protocols: Sequence[IdentificationProtocol],
    part: Participant,
    operator: Operator | None,
) -> None:
    """Refuse, before anything is opened or stimulated (and before the experimenter is asked), what these
    tests cannot run with: a schedule above the participant's limit, the options the identification runner
    does not support (the crash-safe log, LSL), the UDP rig (its protocol carries normalised stimulation in
    the rig's own participant range, not mA from 0), a locked test without a ``[torque]`` sensor, a schedule
    above the rig file's own current limit, and a rig without an experimenter.

    Parameters
    ----------
    cfg : RunConfig
        The trial settings.
    protocols : sequence of IdentificationProtocol
        The tests to run.
    part : Participant
        Whose current limit.
    operator : Operator or None
        The experimenter (needed on a rig).
    """
    for proto in protocols:
        proto.check_for(part, DT_S)  # every test's currents within the limit
    if cfg.log or cfg.lsl:
        raise InputError(
            "identification tests do not write the crash-safe session log or LSL streams yet "
            "(each test's folder holds its data); leave out --log / --lsl"
        )
    choice = cfg.rig_choice
    if isinstance(choice, UdpRigChoice):
        raise InputError(
            "identification tests need currents in mA from 0, which the UDP rig protocol (normalised "
            "stimulation in the rig's own participant range) cannot carry; use a rig file (--rig RIG.toml)"
        )
    if not isinstance(choice, RigFileChoice):
        return
    limit = part.stimulation.I_max_mA
    rig_limit = choice.file.stimulator.limit_mA
    for proto in protocols:
        if proto.locked and choice.file.torque is None:
            raise InputError(
                f"test {proto.test!r} measures isometric torque, but rig file {choice.path} has no [torque] sensor"
            )
        top = max((c.max(initial=0.0) for c in proto.currents_mA(part, DT_S)), default=0.0)
        if top > min(limit, rig_limit) + 1e-9:
            raise InputError(
                f"test {proto.test!r} sends up to {top:g} mA, above rig file {choice.path}'s limit "
                f"{rig_limit:g} mA (refused, not clipped: lower the participant's I_max_mA)"
            )
    if operator is None:
        raise InputError(
            "an identification test on a rig needs the experimenter: give an operator (the command line asks "
            "before each phase)"
        )


def _simulated(
    cfg: RunConfig, truth: Participant, proto: IdentificationProtocol, scale: Stimulation, dt: float
) -> SimulatedRig:
    """The in-process simulated leg of ``truth`` as a rig (the loop's currents from 0 mA reach its muscle
    through its own threshold and saturation)."""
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
    return SimulatedRig(leg, lambda u: felt.u_for_current(float(scale.current_mA(u))))


def _metadata(
    cfg: RunConfig,
    part: Participant,
    truth: Participant,
    proto: IdentificationProtocol,
    leg: SimulatedLeg | None,
    bounds: list[dict[str, Any]],
) -> dict[str, Any]:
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


def _phases(
    cfg: RunConfig,
    part: Participant,
    proto: IdentificationProtocol,
    currents: list[np.ndarray],
    opened: OpenRig,
    operator: Operator | None,
) -> list[SessionPhase]:
    """One loop phase per test phase: its open-loop schedule, the arm set up first (by the software on the
    simulated leg, by the experimenter on a rig), each starting where the schedules before it end."""
    dt, scale = DT_S, current_scale(part)
    estimator = StateEstimator(part.params.Ta, dt, cfg.velocity_filter_s)
    n_max = max(c.size for c in currents)
    off = ReferenceTrajectory(KneeModel(part.params), ReferenceSchedule(((0.0, None),)), dt, n_max, 0)
    stop_file = None if cfg.stop_file is None else Path(cfg.stop_file)
    options = SessionOptions(realtime=opened.realtime, stop_file=stop_file)
    phases, t = [], 0.0
    for i, (phase, amps) in enumerate(zip(proto.phases, currents, strict=True)):
        phases.append(
            SessionPhase(
                f"phase {i} ({phase.setup})",
                OpenLoopStimulation(amps / scale.I_max_mA, dt),
                estimator,
                off,
                amps.size,
                scale,
                setup=_Setup(i, phase, opened.leg, operator),
                supervisor=Supervisor(SupervisorConfig(u_max=min(1.0, opened.rig.u_max)), dt=dt),
                options=options,
                t_offset=t,
            )
        )
        t += amps.size * dt
    return phases


class _Setup:
    """Before phase ``index``: the arm set up, by the software on the simulated leg, else by the experimenter."""

    def __init__(self, index: int, phase: Phase, leg: SimulatedLeg | None, operator: Operator | None) -> None:
        self.index, self.phase, self.leg, self.operator = index, phase, leg, operator

    def __call__(self) -> None:
        if self.leg is not None:
            _setup_leg(self.leg, self.phase)
        else:
            assert self.operator is not None  # check_identification refuses a rig without an experimenter
            self.operator.set_up(self.index, self.phase)


def _bounds(proto: IdentificationProtocol, phases: list[SessionPhase], rec: PhasesRecord) -> list[dict[str, Any]]:
    """Where each phase that ran starts and ends [s] (a phase that stopped early spans the rows it has: a
    real-time loop that skipped a late sample has a gap in its rows, which the fit refuses rather than
    misplace)."""
    dt, out = DT_S, []
    for i, (ph, r) in enumerate(zip(phases, rec.records, strict=False)):
        n = ph.n_steps if r.completed else (round((r.series.t[-1] - ph.t_offset) / dt) + 1 if len(r.series) else 0)
        phase = proto.phases[i]
        out.append(
            {
                "index": i,
                "setup": phase.setup,
                "angle_deg": None if phase.angle is None else math.degrees(phase.angle),
                "start_s": ph.t_offset,
                "end_s": ph.t_offset + n * dt,
            }
        )
    return out


def run_identification(
    cfg: RunConfig,
    part: Participant,
    proto: IdentificationProtocol,
    operator: Operator | None = None,
    *,
    confirmed: bool = False,
) -> TrialResult:
    """Run an identification test and return its trial (all phases in one series).

    Everything is checked first (:func:`check_identification`); then, on a rig, the experimenter confirms the
    test's largest current (unless ``confirmed``), and only then is the rig opened.

    Parameters
    ----------
    cfg : RunConfig
        Plant or rig, seed, sensor noise, real-time pacing, stop file.
    part : Participant
        Whose current limit (and, for ``random`` schedules, current range).
    proto : IdentificationProtocol
        The test.
    operator : Operator, optional
        On a rig: confirms the largest current, then sets the arm up before each phase (lock it, lift the
        leg); on the simulated leg the setup is done in software.
    confirmed : bool
        The experimenter has confirmed the currents already (a battery confirms all its tests at once).
    """
    dt = DT_S
    check_identification(cfg, [proto], part, operator)
    if cfg.on_rig and not confirmed:
        assert operator is not None  # check_identification refuses a rig without an experimenter
        operator.confirm_currents(part, top_currents(part, [proto]))  # the person last
    scale = current_scale(part)
    currents = proto.currents_mA(part, dt)
    truth = leg_participant(cfg, part)
    with open_rig(
        cfg.rig_choice,
        replace(part, stimulation=scale),  # the rig's limit in the loop's scale
        dt=dt,
        simulated=lambda: _simulated(cfg, truth, proto, scale, dt),
        realtime=cfg.realtime,
        realtime_priority=cfg.realtime_priority,
    ) as opened:
        phases = _phases(cfg, part, proto, currents, opened, operator)
        rec = run_phases(opened.rig, phases)
        leg = opened.leg
    series = join_series([r.series for r in rec.records])
    bounds = _bounds(proto, phases, rec)
    meta = _metadata(cfg, part, truth, proto, leg, bounds)
    meta["stop_reason"] = rec.stop_reason
    timing = [r.timing for r in rec.records]
    meta["timing"] = timing[-1] if len(timing) == 1 else {"phases": timing}
    t_end = bounds[-1]["end_s"] if bounds else 0.0
    metrics = Metrics([], [], rms_current_mA(series, (0.0, t_end)), step_time_stats_us(series))
    return TrialResult(series, metrics, meta, None, None, [e.to_dict() for e in rec.events])
