"""One runner for the phases of a trial: the fatigue protocol's isometric tests around its regulation, the
phases of an identification test.

Each :class:`SessionPhase` is one run of the session loop; :func:`run_phases` runs them in order on one rig. Between
two phases the rig is paused (:meth:`~fesmpc.runtime.rig.Rig.pause`: zero current, acknowledged, the rig kept
for the next phase) instead of stopped. A phase that does not complete (the supervisor aborted it, the rig
faulted) ends the sequence: **nothing is stimulated after an abort**, the rig is stopped at once, and what the
stop reported is in the last phase's events. An emergency stop or Ctrl-C propagates (the loop has already set
stimulation to zero; the rig's opener closes it).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..control.base import Controller
from ..control.reference import ReferenceTrajectory
from ..estimation import Estimator
from ..model import Stimulation
from ..plant import Reading
from ..runtime.log import SessionLog
from ..runtime.loop import SessionOptions, SessionRecord, run_session
from ..runtime.motor_guard import MotorGuard
from ..runtime.rig import Rig
from ..runtime.safety import Event, Supervisor
from ..runtime.taps import Tap

__all__ = ["SessionPhase", "PhasesRecord", "run_phases"]


@dataclass
class SessionPhase:
    """One run of the session loop in a sequence.

    Attributes
    ----------
    name : str
        What the phase is (for messages).
    controller : Controller
        Its feedback law or open-loop schedule.
    estimator : Estimator
        Its state estimator.
    reference : ReferenceTrajectory
        Its reference (with the controller's horizon beyond the last sample).
    n_steps : int
        Its samples.
    stimulation : Stimulation
        The conversion of the normalised stimulation to mA, and the hard limit.
    setup : callable or None
        Called before the phase runs (the arm locked, the experimenter asked), with stimulation zero.
    supervisor : Supervisor or None
        Its safety supervisor (default: the loop's, with the participant's limit).
    fallback : Controller or None
        Takes over if the controller fails.
    motor_guard : MotorGuard or None
        On a rig with a knee motor, the supervisor's rules for its torque (required there).
    log : SessionLog or None
        Crash-safe log of the phase.
    taps : sequence of Tap
        Outputs fed every sample and event.
    options : SessionOptions
        Pacing and stopping.
    t_offset : float
        Added to the phase's recorded times [s].
    """

    name: str
    controller: Controller
    estimator: Estimator
    reference: ReferenceTrajectory
    n_steps: int
    stimulation: Stimulation
    setup: Callable[[], None] | None = None
    supervisor: Supervisor | None = None
    fallback: Controller | None = None
    motor_guard: MotorGuard | None = None
    log: SessionLog | None = None
    taps: Sequence[Tap] = ()
    options: SessionOptions = field(default_factory=SessionOptions)
    t_offset: float = 0.0


@dataclass
class PhasesRecord:
    """What :func:`run_phases` ran.

    Attributes
    ----------
    records : list of SessionRecord
        One per phase that ran, in order (fewer than the phases after an abort).
    completed : bool
        Whether every phase ran to its end.
    stop_reason : str
        ``"completed"``, or why the phase that stopped the sequence stopped.
    """

    records: list[SessionRecord]
    completed: bool
    stop_reason: str

    @property
    def events(self) -> list[Event]:
        """The events of every phase, in order."""
        return [e for rec in self.records for e in rec.events]


class _Pausing:
    """``rig`` with its stop replaced by a pause: a phase that is not the last ends without ending the rig."""

    def __init__(self, rig: Rig) -> None:
        self.inner = rig
        self.u_max = rig.u_max
        self.inputs = rig.inputs

    def read(self) -> Reading:
        return self.inner.read()

    def write(self, u: float, current_mA: float, *, motor_Nm: float = 0.0) -> None:
        if motor_Nm == 0.0:
            self.inner.write(u, current_mA)  # what a rig without a motor (or a test's) takes
        else:
            self.inner.write(u, current_mA, motor_Nm=motor_Nm)

    def delivered_mA(self) -> float:
        return self.inner.delivered_mA()

    def stop_stimulation(self) -> None:
        self.inner.pause()

    def pause(self) -> None:
        self.inner.pause()

    def close(self) -> None:
        self.inner.close()

    def true_state(self) -> np.ndarray | None:
        return self.inner.true_state()

    def warmup(self) -> None:
        self.inner.warmup()

    def drain_events(self) -> list[dict[str, Any]]:
        return self.inner.drain_events()


def run_phases(rig: Rig, phases: Sequence[SessionPhase]) -> PhasesRecord:
    """Run ``phases`` in order on ``rig``; a phase that does not complete ends the sequence.

    Parameters
    ----------
    rig : Rig
        The rig of every phase (opened by the caller, who closes it).
    phases : sequence of SessionPhase
        The phases, in order.

    Raises
    ------
    EmergencyStop, KeyboardInterrupt
        From the loop, after stimulation was set to zero.
    """
    records: list[SessionRecord] = []
    for i, ph in enumerate(phases):
        last = i == len(phases) - 1
        if ph.setup is not None:
            ph.setup()
        rec = run_session(
            rig if last else _Pausing(rig),
            ph.estimator,
            ph.controller,
            ph.reference,
            ph.n_steps,
            ph.stimulation,
            supervisor=ph.supervisor,
            fallback=ph.fallback,
            motor_guard=ph.motor_guard,
            log=ph.log,
            options=ph.options,
            t_offset=ph.t_offset,
            taps=ph.taps,
        )
        records.append(rec)
        if not rec.completed:
            if not last:  # the phase only paused the rig: stop it now, and keep what the stop reported
                rig.stop_stimulation()
                k = len(rec.series)
                t = ph.t_offset + k * ph.reference.dt
                rec.events += [
                    Event(k, t, f"rig_{e.get('kind', 'event')}", str(e.get("detail", ""))) for e in rig.drain_events()
                ]
            return PhasesRecord(records, False, rec.stop_reason)
    return PhasesRecord(records, True, "completed")
