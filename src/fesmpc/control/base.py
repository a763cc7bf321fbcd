"""The interface shared by every controller (NMPC, LQR, PID)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from ..errors import InputError
from .reference import ReferenceTrajectory

__all__ = ["Controller", "StepInfo", "InvalidEstimateError", "check_estimate", "DisturbanceSource"]


class InvalidEstimateError(InputError):
    """The state estimate given to a controller is not finite or has the wrong shape."""


def check_estimate(x: np.ndarray) -> None:
    """Raise :class:`InvalidEstimateError` unless ``x`` is a finite state ``[theta, omega, a]``."""
    if len(x) != 3:
        raise InvalidEstimateError(f"state estimate must have 3 entries [theta, omega, a], got {len(x)}")
    if not (math.isfinite(x[0]) and math.isfinite(x[1]) and math.isfinite(x[2])):
        raise InvalidEstimateError(
            f"state estimate must be finite, got theta={x[0]!r} rad, omega={x[1]!r} rad/s, a={x[2]!r}"
        )


@dataclass(frozen=True)
class StepInfo:
    """Diagnostics of one control step.

    Attributes
    ----------
    J : float
        Cost of the applied input trajectory (NaN for controllers without one).
    iterations : int
        Solver iterations.
    grad_norm : float
        Projected-gradient norm (NaN if not applicable).
    step_size : float
        Last step size of the solver (NaN if not applicable).
    solve_time_s : float
        Time spent in the controller's step [s].
    """

    J: float = math.nan
    iterations: int = 0
    grad_norm: float = math.nan
    step_size: float = math.nan
    solve_time_s: float = 0.0


@runtime_checkable
class Controller(Protocol):
    """A feedback law ``u = step(x_est, k)`` on normalised stimulation ``u`` in [0, 1].

    ``k`` is the index of the control sample (time ``k dt``); the reference comes from the trajectory set
    with :meth:`set_reference`, which may be replaced at any time without rebuilding the controller.
    Controllers return 0 where the reference is inactive (regulation off).
    """

    #: Name in the metadata ("nmpc", "pid", ...).
    name: str
    #: Control period [s].
    dt: float
    #: Stages of the reference the controller reads beyond the current sample (the NMPC's horizon N; 0 for
    #: the others): a session's reference is built that far past its last sample.
    horizon: int

    def reset(self) -> None:
        """Forget all internal state (warm starts, integrators)."""

    def warmup(self) -> None:
        """Load compiled code (and anything else slow on first use) before the first timed step; leaves the
        controller as :meth:`reset` does. A no-op for controllers with nothing to load."""

    def set_reference(self, reference: ReferenceTrajectory) -> None:
        """Use ``reference`` from now on."""

    def step(self, x_est: np.ndarray, k: int) -> float | np.ndarray:
        """Normalised stimulation for state estimate ``x_est = [theta, omega, a]`` at sample ``k``; on the hybrid
        machine, the command of its inputs ``(stim [-], motor_Nm [N m])`` (a number there is the stimulation
        alone, the motor at 0 N m)."""

    def info(self) -> StepInfo:
        """Diagnostics of the last step (the session loop records ``J`` and ``iterations`` of every
        controller; those without them return the :class:`StepInfo` defaults)."""


@runtime_checkable
class DisturbanceSource(Protocol):
    """What the offset-free and fatigue-aware NMPC read from their observer every step (the observer is also
    the session's estimator; :class:`~fesmpc.estimation.DisturbanceEKF` is one).

    Attributes
    ----------
    kind : str
        ``"offset"`` or ``"fatigue"``.
    """

    @property
    def kind(self) -> str:
        """``"offset"`` or ``"fatigue"``."""
        ...

    def model_disturbance(self) -> tuple[float, float, float]:
        """``(tau_d [N m], mu parameter [-], fitness [-])`` for the controller's model now."""

    @property
    def motor_held_Nm(self) -> float:
        """On the hybrid knee, the motor torque held over the last sample [N m] (positive extends; 0 without a
        motor): an external torque to a controller of the stimulation alone."""
        ...

    def check_references(self, angles: list[float]) -> None:
        """Raise if offset-free tracking is impossible at these reference angles [rad]."""
