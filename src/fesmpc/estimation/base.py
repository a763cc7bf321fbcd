"""The estimator role of the session loop: every method the loop calls, and a base with the defaults.

The loop gives an estimator the measured angle, the stimulation held since the last sample and the rig's
torque, and records its disturbance and fitness estimates (NaN for an estimator that has none). The chapter's
:class:`~fesmpc.estimation.derivative.StateEstimator` and the observers of
:class:`~fesmpc.estimation.ekf.DisturbanceEKF` both play it.
"""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["Estimator", "EstimatorBase"]


@runtime_checkable
class Estimator(Protocol):
    """What the session loop asks of its state estimator every sample."""

    def reset(self, a0: float = 0.0) -> None:
        """Start over with activation ``a0`` [-]."""
        ...

    def update(
        self, theta_meas: float, u_sent: float, torque_Nm: float = math.nan, *, motor_Nm: float = 0.0
    ) -> np.ndarray:
        """The estimate ``[theta, omega, a]`` after a valid reading: angle [rad], stimulation held since the
        last sample [-], the rig's torque [N m] (NaN: not measured), the knee motor's torque held since the
        last sample [N m] (0 without a motor; the session passes it only on a rig with one)."""
        ...

    def invalidate(self, u_sent: float, *, motor_Nm: float = 0.0) -> np.ndarray:
        """The estimate after a sample without a valid angle (stimulation [-] and motor torque [N m] held)."""
        ...

    def warmup(self) -> None:
        """Load compiled code before a real-time run (a no-op where there is none)."""
        ...

    @property
    def disturbance_Nm(self) -> float:
        """The estimated torque offset [N m] (NaN: not estimated)."""
        ...

    @property
    def fitness(self) -> float:
        """The estimated fitness of the muscle [-] (NaN: not estimated)."""
        ...


class EstimatorBase:
    """The defaults of an :class:`Estimator` that estimates the state alone: nothing to load, no
    disturbance, no fitness."""

    def warmup(self) -> None:
        """Nothing to load."""

    @property
    def disturbance_Nm(self) -> float:
        """NaN: no disturbance is estimated."""
        return math.nan

    @property
    def fitness(self) -> float:
        """NaN: no fitness is estimated."""
        return math.nan
