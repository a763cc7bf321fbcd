"""A PID controller of the knee angle, like the one the chapter compares the NMPC against."""

from __future__ import annotations

import time

import numpy as np

from ..defaults import DT_S
from ..errors import InputError
from ..model import Participant, PIDGains
from .base import StepInfo, check_estimate
from .ocp import InputBox
from .reference import ReferenceTrajectory

__all__ = ["PID"]


class PID:
    """PID on the angle error ``e = theta - theta_ref`` [rad] (flexed more than asked -> more stimulation).

    ``u = clip(kp e + ki int(e) + kd omega, lower, upper)``: the derivative acts on the estimated velocity
    (no derivative kick at reference steps); the integral is conditionally frozen while the output is
    saturated in the direction of the error (anti-windup). The integral starts at 0 when regulation starts.

    Parameters
    ----------
    gains : PIDGains
        ``kp`` [1/rad], ``ki`` [1/(rad s)], ``kd`` [s/rad].
    bounds : InputBox
        Output limits (the participant's current limit).
    dt : float
        Control period [s].
    """

    name = "pid"
    #: Stages of the reference read beyond the current sample: none.
    horizon = 0

    def __init__(self, gains: PIDGains, bounds: InputBox | None = None, dt: float = DT_S) -> None:
        self.gains = gains
        self.bounds = bounds or InputBox()
        self.dt = float(dt)
        self._reference: ReferenceTrajectory | None = None
        self._integral = 0.0
        self._t = 0.0

    @classmethod
    def for_participant(cls, participant: Participant, *, dt: float = DT_S) -> PID:
        """PID with the participant's gains and current limit."""
        return cls(participant.pid, InputBox(0.0, min(1.0, participant.stimulation.u_max)), dt)

    def reset(self) -> None:
        """Clear the integral."""
        self._integral = 0.0

    def set_reference(self, reference: ReferenceTrajectory) -> None:
        """Use ``reference`` from now on."""
        self._reference = reference

    @property
    def integral(self) -> float:
        """Current integral of the error [rad s]."""
        return self._integral

    def step(self, x_est: np.ndarray, k: int) -> float:
        """Normalised stimulation for ``x_est`` at sample ``k``."""
        t0 = time.perf_counter()
        check_estimate(x_est)
        ref = self._reference
        if ref is None:
            raise InputError("PID has no reference: call set_reference() first")
        if not ref.active[k]:
            self._integral = 0.0
            self._t = time.perf_counter() - t0
            return 0.0
        g = self.gains
        e = float(x_est[0]) - float(ref.theta[k])
        lo, hi = self.bounds.lower, self.bounds.upper
        integral = self._integral + e * self.dt
        u = g.kp * e + g.ki * integral + g.kd * float(x_est[1])
        if (u > hi and e > 0) or (u < lo and e < 0):
            integral = self._integral  # anti-windup: do not integrate further into saturation
            u = g.kp * e + g.ki * integral + g.kd * float(x_est[1])
        self._integral = integral
        u = min(max(u, lo), hi)
        self._t = time.perf_counter() - t0
        return u

    def warmup(self) -> None:
        """Nothing to load (plain Python)."""

    def info(self) -> StepInfo:
        """Diagnostics of the last step."""
        return StepInfo(solve_time_s=self._t)
