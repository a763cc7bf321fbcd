"""A PID controller of the knee angle, like the one the chapter compares the NMPC against."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from ..defaults import DT_S
from ..errors import InputError
from ..model import KneeModel, Participant, PIDGains
from ..model.actuators import Actuator, motor_actuator
from ..model.motor import MotorParams
from .base import StepInfo, check_estimate
from .ocp import InputBox
from .reference import ReferenceTrajectory

__all__ = ["PID", "MOTOR_GAINS"]

#: Gains of the knee motor's PID, in N m: ``kp`` [N m/rad], ``ki`` [N m/(rad s)], ``kd`` [N m s/rad]. For P1
#: with the 15 lb load (1.2 kg m^2 about the knee with the rotor) they place the closed loop's natural
#: frequency near 11 rad/s with a damping ratio near 0.7 (with the leg's own damping), and the integral
#: (time constant kp/ki = 0.5 s) builds the holding torque.
MOTOR_GAINS = PIDGains(kp=150.0, ki=300.0, kd=15.0)


class PID:
    """PID on the angle error ``e = theta - theta_ref`` [rad] (flexed more than asked -> more stimulation).

    ``u = clip(kp e + ki int(e) + kd omega, lower, upper)``: the derivative acts on the estimated velocity
    (no derivative kick at reference steps); the integral is conditionally frozen while the output is
    saturated in the direction of the error (anti-windup). The integral starts at 0 when regulation starts.

    Parameters
    ----------
    gains : PIDGains
        ``kp`` [1/rad], ``ki`` [1/(rad s)], ``kd`` [s/rad].
    bounds : InputBox or Actuator
        Output limits: the participant's current limit, or an actuator's bounds (the motor's, in N m).
    dt : float
        Control period [s].
    feedforward : callable, optional
        ``feedforward(theta_ref) -> output``: added to the PID's output (the motor's holding torque at the
        reference angle, :meth:`for_motor`); none for the chapter's PID.
    """

    name = "pid"
    #: Stages of the reference read beyond the current sample: none.
    horizon = 0

    def __init__(
        self,
        gains: PIDGains,
        bounds: InputBox | Actuator | None = None,
        dt: float = DT_S,
        feedforward: Callable[[float], float] | None = None,
    ) -> None:
        self.gains = gains
        self.feedforward = feedforward
        self.bounds = bounds or InputBox()
        self.dt = float(dt)
        self._reference: ReferenceTrajectory | None = None
        self._integral = 0.0
        self._t = 0.0

    @classmethod
    def for_participant(
        cls, participant: Participant, *, dt: float = DT_S, feedforward: Callable[[float], float] | None = None
    ) -> PID:
        """PID with the participant's gains and current limit (and a feedforward, if given: the chapter's PID
        has none).

        Parameters
        ----------
        participant : Participant
            Gives the gains (its ``pid``) and the upper output bound ``min(1, stimulation.u_max)``.
        dt : float
            Control period [s].
        feedforward : callable, optional
            ``feedforward(theta_ref [rad]) -> u [-]``, added to the PID's output.
        """
        return cls(participant.pid, InputBox(0.0, min(1.0, participant.stimulation.u_max)), dt, feedforward)

    @classmethod
    def for_motor(cls, motor: MotorParams, model: KneeModel, gains: PIDGains = MOTOR_GAINS, *, dt: float = DT_S) -> PID:
        """PID of the knee motor's torque [N m] within its bounds around the torque that holds the resting leg
        at the reference angle (gravity, load and elasticity, from ``model``): the motor holds the leg from its
        first sample, without waiting for an integral to build (the hybrid machine's motor controller).

        Parameters
        ----------
        motor : MotorParams
            The motor (its torque bound).
        model : KneeModel
            The controller's model of the leg (with its load), for the holding torque.
        gains : PIDGains
            Gains in N m (default ``fesmpc.control.pid.MOTOR_GAINS``).
        dt : float
            Control period [s].
        """
        inertia = model.params.inertia_total
        cache: dict[float, float] = {}  # per reference angle: the step calls it every sample

        def holding(theta: float) -> float:
            # the muscle off, at rest: the torque the model's acceleration there calls for
            if theta not in cache:
                cache[theta] = float(inertia * model.rhs(np.array([theta, 0.0, 0.0]), 0.0)[1])
            return cache[theta]

        return cls(gains, motor_actuator(motor), dt, feedforward=holding)

    def reset(self) -> None:
        """Clear the integral."""
        self._integral = 0.0

    def set_reference(self, reference: ReferenceTrajectory) -> None:
        """Use ``reference`` from now on.

        Parameters
        ----------
        reference : ReferenceTrajectory
            The reference sampled on the control grid (its ``theta`` and ``active`` per sample).
        """
        self._reference = reference

    @property
    def integral(self) -> float:
        """Current integral of the error [rad s]."""
        return self._integral

    def step(self, x_est: np.ndarray, k: int) -> float:
        """Normalised stimulation for ``x_est`` at sample ``k`` (the motor's torque [N m] for a PID made by
        :meth:`for_motor`); 0, and the integral cleared, where the reference is off.

        Parameters
        ----------
        x_est : ndarray, shape (3,)
            Estimated state ``[theta [rad], omega [rad/s], a [-]]`` (the PID reads ``theta`` and ``omega``).
        k : int
            Sample index on the control grid (the reference's index, time ``k dt``).
        """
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
        ff = 0.0 if self.feedforward is None else self.feedforward(float(ref.theta[k]))
        integral = self._integral + e * self.dt
        u = ff + g.kp * e + g.ki * integral + g.kd * float(x_est[1])
        if (u > hi and e > 0) or (u < lo and e < 0):
            integral = self._integral  # anti-windup: do not integrate further into saturation
            u = ff + g.kp * e + g.ki * integral + g.kd * float(x_est[1])
        self._integral = integral
        u = min(max(u, lo), hi)
        self._t = time.perf_counter() - t0
        return u

    def warmup(self) -> None:
        """Nothing to load (plain Python)."""

    def info(self) -> StepInfo:
        """Diagnostics of the last step."""
        return StepInfo(solve_time_s=self._t)
