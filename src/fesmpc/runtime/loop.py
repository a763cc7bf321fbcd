"""The session loop: one loop for every protocol, controller and rig.

Every sample: read the rig, estimate the state, ask the controller, pass the command through the safety
supervisor, write the rig, record. Stimulation is set to zero on every way out of the loop (``finally``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ..control.base import Controller
from ..control.reference import ReferenceTrajectory
from ..estimation import StateEstimator
from ..model import Stimulation
from ..results import TimeSeries
from .rig import Rig
from .safety import Event, Supervisor

__all__ = ["SessionRecord", "run_session"]


@dataclass
class SessionRecord:
    """What one run of the loop recorded.

    Attributes
    ----------
    series : TimeSeries
        One row per completed sample.
    events : list of Event
        Supervisor interventions and other incidents.
    completed : bool
        Whether all samples ran (False if the loop was stopped early).
    """

    series: TimeSeries
    events: list[Event] = field(default_factory=list)
    completed: bool = True


class _Recorder:
    """Preallocated columns, filled sample by sample."""

    def __init__(self, n: int) -> None:
        self.n = 0
        self.cols = {name: np.full(n, np.nan) for name in TimeSeries.__dataclass_fields__}

    def series(self) -> TimeSeries:
        return TimeSeries(**{k: v[: self.n].copy() for k, v in self.cols.items()})


def run_session(
    rig: Rig,
    estimator: StateEstimator,
    controller: Controller,
    reference: ReferenceTrajectory,
    n_steps: int,
    stimulation: Stimulation,
    *,
    supervisor: Supervisor | None = None,
    t_offset: float = 0.0,
    on_sample: Callable[[int, dict[str, float]], None] | None = None,
) -> SessionRecord:
    """Run ``n_steps`` control samples.

    Parameters
    ----------
    rig : Rig
        Sensors and stimulator (simulated or real).
    estimator : StateEstimator
        Velocity and activation estimation from the measured angle and the stimulation sent.
    controller : Controller
        The feedback law; its reference is set to ``reference``.
    reference : ReferenceTrajectory
        Reference on the control grid (with the horizon beyond the last sample).
    n_steps : int
        Number of samples.
    stimulation : Stimulation
        The participant's stimulator settings (current conversion).
    supervisor : Supervisor, optional
        Safety checks (a default current-limit supervisor from ``stimulation`` if omitted).
    t_offset : float
        Added to the recorded times [s] (phases of a sequence).
    on_sample : callable, optional
        Called after every sample with ``(k, row)`` (logging, progress).
    """
    from .safety import SupervisorConfig

    sup = supervisor or Supervisor(SupervisorConfig(u_max=min(1.0, stimulation.u_max)))
    controller.set_reference(reference)
    controller.reset()
    estimator.reset()
    rec = _Recorder(n_steps)
    c = rec.cols
    dt = reference.dt
    u_prev = 0.0
    thr, span = stimulation.I_thr_mA, stimulation.I_sat_mA - stimulation.I_thr_mA
    completed = False
    perf = time.perf_counter
    try:
        for k in range(n_steps):
            r = rig.read()
            t = t_offset + k * dt
            try:
                x = estimator.update(r.angle_rad, u_prev)
            except ValueError as err:
                sup.event(k, t, "sensor_error", str(err))
                raise
            t0 = perf()
            try:
                u_cmd = controller.step(x, k)
            except Exception as err:  # noqa: BLE001 - any controller failure means stimulation off
                u_cmd = math.nan
                u = sup.controller_failed(k, t, err)
            else:
                u = sup.step(u_cmd, k, t)
            step_time = perf() - t0
            rig.write(u)
            info = controller.info() if controller.name == "nmpc" else None
            truth = rig.true_state()
            i = rec.n
            c["t"][i] = t
            c["theta"][i] = r.angle_rad
            c["theta_ref"][i] = reference.theta[k] if reference.active[k] else math.nan
            c["omega_est"][i] = x[1]
            c["a_est"][i] = x[2]
            if truth is not None:
                c["theta_true"][i] = truth[0]
                c["a_true"][i] = truth[2]
                c["mu_true"][i] = truth[3]
            c["u_cmd"][i] = u_cmd
            c["u"][i] = u
            c["current_mA"][i] = thr + u * span if u > 0.0 else 0.0
            c["torque"][i] = r.torque_Nm
            c["step_time"][i] = step_time
            if info is not None:
                c["cost"][i] = info.J
                c["iterations"][i] = info.iterations
            else:
                c["iterations"][i] = 0
            rec.n += 1
            u_prev = u
            if on_sample is not None:
                on_sample(k, {name: col[i] for name, col in c.items()})
        completed = True
    finally:
        rig.stop_stimulation()
    return SessionRecord(rec.series(), list(sup.events), completed)
