"""State estimation as the chapter did it: only the angle is measured.

Velocity is a discrete derivative of the measured angle (optionally low-pass filtered); activation is
integrated from the activation equation ``a_dot = (u - a) / Ta`` with the stimulation actually sent (exact
zero-order-hold discretisation, since the stimulation is held between samples).
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from .base import EstimatorBase

__all__ = ["StateEstimator", "InvalidMeasurementError"]


class InvalidMeasurementError(InputError):
    """A sensor reading is not a finite number."""


class StateEstimator(EstimatorBase):
    """Estimate ``[theta, omega, a]`` from the measured angle and the stimulation sent.

    Parameters
    ----------
    Ta : float
        Activation time constant of the controller's model [s].
    dt : float
        Sampling period [s].
    velocity_filter_s : float or None
        Time constant of a first-order low-pass filter on the differentiated angle [s]; None = raw
        backward difference (the chapter's discrete derivative).
    """

    def __init__(self, Ta: float, dt: float, velocity_filter_s: float | None = None) -> None:
        if not (math.isfinite(Ta) and Ta > 0):
            raise InputError(f"`Ta` must be > 0 s, got {Ta!r}")
        if not (math.isfinite(dt) and dt > 0):
            raise InputError(f"`dt` must be > 0 s, got {dt!r}")
        if velocity_filter_s is not None and not (math.isfinite(velocity_filter_s) and velocity_filter_s > 0):
            raise InputError(f"`velocity_filter_s` must be None or > 0 s, got {velocity_filter_s!r}")
        self.Ta = float(Ta)
        self.dt = float(dt)
        self.velocity_filter_s = velocity_filter_s
        self._decay = math.exp(-self.dt / self.Ta)
        self._alpha = 1.0 if velocity_filter_s is None else self.dt / (velocity_filter_s + self.dt)
        self.x = np.zeros(3)
        self._theta_prev = math.nan

    def reset(self, a0: float = 0.0) -> None:
        """Start over: no previous angle (velocity 0 at the first sample), activation ``a0``.

        Parameters
        ----------
        a0 : float, default 0.0
            Activation estimate to start from [-] (0: the muscle at rest).
        """
        self.x[:] = (math.nan, 0.0, a0)
        self._theta_prev = math.nan

    def update(
        self, theta_meas: float, u_sent: float, torque_Nm: float = math.nan, *, motor_Nm: float = 0.0
    ) -> np.ndarray:
        """Estimate at a new sample, given the measured angle [rad] and the stimulation held since the last
        sample [-]. Returns the estimate ``[theta, omega, a]`` (a view, overwritten by the next update).

        Parameters
        ----------
        theta_meas : float
            Measured angle [rad].
        u_sent : float
            Normalised stimulation held since the last sample [-].
        torque_Nm : float
            The rig's torque reading [N m]; unused (the chapter's estimator measures only the angle).
        motor_Nm : float
            The knee motor's torque held [N m]; unused (the velocity is the angle's, the activation the
            stimulation's).
        """
        if not math.isfinite(theta_meas):
            raise InvalidMeasurementError(f"measured angle must be finite, got {theta_meas!r}")
        x = self.x
        if math.isnan(self._theta_prev):
            omega = 0.0
        else:
            raw = (theta_meas - self._theta_prev) / self.dt
            omega = x[1] + self._alpha * (raw - x[1])
        self._theta_prev = theta_meas
        x[0] = theta_meas
        x[1] = omega
        x[2] = u_sent + (x[2] - u_sent) * self._decay
        return x

    def invalidate(self, u_sent: float, *, motor_Nm: float = 0.0) -> np.ndarray:
        """No valid angle this sample: keep integrating the activation, hold the angle, and restart the
        velocity derivative at the next valid reading (velocity 0 until then).

        Parameters
        ----------
        u_sent : float
            Normalised stimulation held since the last sample [-].
        motor_Nm : float
            The knee motor's torque held [N m]; unused.

        Returns
        -------
        ndarray, shape (3,)
            The estimate ``[theta, omega, a]`` (a view, overwritten by the next update).
        """
        x = self.x
        x[1] = 0.0
        x[2] = u_sent + (x[2] - u_sent) * self._decay
        self._theta_prev = math.nan
        return x
