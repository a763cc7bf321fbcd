"""The knee motor of a hybrid (FES + motor) leg-extension machine: its parameters and the ``[motor]`` table.

The motor is a joint torque at the knee beside the quadriceps (Kirsch et al., IEEE TNSRE 2018): positive
torque extends the knee, as the muscle does. A geared motor reflects its rotor inertia times the gear ratio
squared onto the knee and adds viscous friction; its drive's torque loop may lag the command (a first-order
lag, when the user gives one). The equations are in :func:`fesmpc.model.symbolic.knee_dynamics` (``motor=True``).

The defaults describe a geared brushless motor sized for the built-in participants on the chapter's machine:

- ``tau_max_Nm = 40``: the largest torque their legs with the 15 lb load need to be held at 40 deg is 29.3 N m
  (P2; P1 26.6, P3 25.6), so 40 N m holds each of them there with more than a quarter of its range to spare
  for the transients of regulation. It is the bound of the motor's box in a controller, not of the drive.
- ``J_reflected_kgm2 = 0.025``: a rotor of about 1e-5 kg m^2 through a 50:1 gear (1e-5 * 50^2), a tenth of the
  shank's own inertia (0.29-0.41 kg m^2).
- ``B_Nms_per_rad = 0.2``: the gear's viscous friction reflected to the knee, small beside the leg's own damping
  (B3 = 3.5 N m s/rad for P1).
- ``T_lag_s = 0``: no lag; a servo drive's current loop settles in about a millisecond, below the simulated
  leg's 1 ms step. Give one (in [1 ms, 0.5 s]) for a slower drive.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING

import numpy as np
from pydantic import Field, model_validator

from ..errors import InputError
from .validation import StrictModel

if TYPE_CHECKING:
    from .params import KneeParams

__all__ = ["MotorParams", "MOTOR_PARAM_NAMES", "MotorSection", "T_LAG_RANGE_S"]

#: Parameters the hybrid model appends to the parameter vector, after the muscle model's extra parameters:
#: reflected inertia [kg m^2], viscous friction [N m s/rad], and the rate of the torque lag [1/s] (0 = no lag).
MOTOR_PARAM_NAMES: tuple[str, ...] = ("J_mot", "B_mot", "mot_rate")
#: Allowed range of a torque lag's time constant [s] (or 0: none). Below 1 ms the simulated leg's step (1 ms)
#: could not resolve it; above 0.5 s it is no longer a torque-controlled drive.
T_LAG_RANGE_S: tuple[float, float] = (0.001, 0.5)


@dataclass(frozen=True)
class MotorParams:
    """The knee motor as the leg sees it.

    Parameters
    ----------
    tau_max_Nm : float
        Largest torque the motor may apply at the knee, either way [N m] (the box ``[-tau_max, tau_max]``).
    J_reflected_kgm2 : float
        Rotor inertia reflected to the knee (rotor inertia times gear ratio squared) [kg m^2], added to the
        shank's.
    B_Nms_per_rad : float
        Viscous friction of motor and gear at the knee [N m s/rad].
    T_lag_s : float
        Time constant of a first-order lag from the commanded to the applied torque [s]; 0 = none.
    """

    tau_max_Nm: float = 40.0
    J_reflected_kgm2: float = 0.025
    B_Nms_per_rad: float = 0.2
    T_lag_s: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise InputError(f"MotorParams.{f.name} must be a finite number, got {value!r}")
        if not 0.0 < self.tau_max_Nm <= 200.0:
            raise InputError(f"MotorParams.tau_max_Nm must be in (0, 200] N m, got {self.tau_max_Nm!r}")
        if not 0.0 <= self.J_reflected_kgm2 <= 5.0:
            raise InputError(f"MotorParams.J_reflected_kgm2 must be in [0, 5] kg m^2, got {self.J_reflected_kgm2!r}")
        if not 0.0 <= self.B_Nms_per_rad <= 50.0:
            raise InputError(f"MotorParams.B_Nms_per_rad must be in [0, 50] N m s/rad, got {self.B_Nms_per_rad!r}")
        lo, hi = T_LAG_RANGE_S
        if self.T_lag_s != 0.0 and not lo <= self.T_lag_s <= hi:
            raise InputError(f"MotorParams.T_lag_s must be 0 (no lag) or in [{lo}, {hi}] s, got {self.T_lag_s!r}")

    @property
    def lagged(self) -> bool:
        """Whether the applied torque lags the command (a fifth state in the hybrid model)."""
        return self.T_lag_s > 0.0

    def attached(self, params: KneeParams) -> KneeParams:
        """The one-input knee's parameters with this motor attached: the reflected rotor inertia added to the
        shank's ``J`` and the motor's friction to the viscous ``B3``.

        The hybrid knee with its torque as a known input is this knee driven by the external torque
        ``-motor_Nm`` (positive flexes), exactly when the motor has no lag. An observer of the one-input
        model (the fatigue EKF) estimates the hybrid leg with these parameters.

        Parameters
        ----------
        params : KneeParams
            The leg alone (shank, foot, quadriceps, any load on the arm).
        """
        return replace(params, J=params.J + self.J_reflected_kgm2, B3=params.B3 + self.B_Nms_per_rad)

    def vector(self) -> np.ndarray:
        """The values of :data:`MOTOR_PARAM_NAMES`, in order, to append to the parameter vector."""
        rate = 1.0 / self.T_lag_s if self.lagged else 0.0
        return np.array([self.J_reflected_kgm2, self.B_Nms_per_rad, rate], dtype=np.float64)


class MotorSection(StrictModel):
    """The ``[motor]`` table of a participant file: the knee motor of the machine the person sits in.

    Every key is optional (the defaults of :class:`MotorParams`); unknown keys are errors.
    """

    tau_max_Nm: float = Field(default=MotorParams.tau_max_Nm, gt=0, le=200, allow_inf_nan=False)
    J_reflected_kgm2: float = Field(default=MotorParams.J_reflected_kgm2, ge=0, le=5, allow_inf_nan=False)
    B_Nms_per_rad: float = Field(default=MotorParams.B_Nms_per_rad, ge=0, le=50, allow_inf_nan=False)
    T_lag_s: float = Field(default=MotorParams.T_lag_s, ge=0, le=T_LAG_RANGE_S[1], allow_inf_nan=False)

    @model_validator(mode="after")
    def _lag(self) -> MotorSection:
        if self.T_lag_s != 0.0 and self.T_lag_s < T_LAG_RANGE_S[0]:
            raise InputError(
                f"`T_lag_s` must be 0 (no lag) or in [{T_LAG_RANGE_S[0]}, {T_LAG_RANGE_S[1]}] s, got {self.T_lag_s}"
            )
        return self

    def params(self) -> MotorParams:
        """The validated table as :class:`MotorParams`."""
        return MotorParams(**self.model_dump())
