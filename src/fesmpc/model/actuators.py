"""The inputs a controller commands, declared: each one's name, unit, bounds and safe value.

A session's input is a vector of actuators rather than one scalar: the chapter's leg has one, the normalised
stimulation of the quadriceps (``stim`` in ``[0, u_max]``, turned into mA through the participant's threshold
and saturation); the hybrid machine adds the knee motor's torque (``motor_Nm`` in ``[-tau_max, tau_max]``).
A further input (a hamstrings channel, say) is one more :class:`Actuator` in the tuple, not a special case.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .motor import MotorParams

__all__ = ["Actuator", "Actuators", "stimulation_actuator", "motor_actuator", "stimulation_only", "hybrid"]


@dataclass(frozen=True)
class Actuator:
    """One input of the leg.

    Attributes
    ----------
    name : str
        Identifier, also the column of the time series and the log (``stim``, ``motor_Nm``).
    unit : str
        Unit of the commanded value (``"-"`` for the normalised stimulation, ``"N m"`` for a torque).
    lower, upper : float
        Bounds of the command, ``lower <= upper`` (the box of the controller's optimisation).
    safe : float
        The value every stop path commands (zero stimulation, zero torque), within the bounds.
    description : str
        What the input is, for the reader of a log.
    """

    name: str
    unit: str
    lower: float
    upper: float
    safe: float = 0.0
    description: str = ""

    def __post_init__(self) -> None:
        if not self.name.isidentifier():
            raise InputError(f"Actuator.name must be an identifier, got {self.name!r}")
        if not (math.isfinite(self.lower) and math.isfinite(self.upper) and self.lower <= self.upper):
            raise InputError(
                f"actuator {self.name!r}: bounds must be finite with lower <= upper, got [{self.lower}, {self.upper}]"
            )
        if not self.lower <= self.safe <= self.upper:
            raise InputError(f"actuator {self.name!r}: safe value {self.safe} outside [{self.lower}, {self.upper}]")

    def check(self, value: float) -> float:
        """``value`` as a float if it is finite and within the bounds; otherwise an :class:`InputError` naming
        the input and its range (a command is never clipped silently).

        Parameters
        ----------
        value : float
            The command, in :attr:`unit`.
        """
        v = float(value)
        if not (math.isfinite(v) and self.lower <= v <= self.upper):
            raise InputError(f"`{self.name}` must be in [{self.lower:g}, {self.upper:g}] {self.unit}, got {value!r}")
        return v


@dataclass(frozen=True)
class Actuators:
    """The inputs of a leg, in the order of the command vector.

    Attributes
    ----------
    inputs : tuple of Actuator
        At least one, names unique.
    """

    inputs: tuple[Actuator, ...]

    def __post_init__(self) -> None:
        names = [a.name for a in self.inputs]
        if not names or len(set(names)) != len(names):
            raise InputError(f"actuators must be one or more inputs with unique names, got {names}")

    @property
    def names(self) -> tuple[str, ...]:
        """The inputs' names, in order."""
        return tuple(a.name for a in self.inputs)

    @property
    def size(self) -> int:
        """Number of inputs."""
        return len(self.inputs)

    @property
    def lower(self) -> np.ndarray:
        """Lower bounds, in order."""
        return np.array([a.lower for a in self.inputs])

    @property
    def upper(self) -> np.ndarray:
        """Upper bounds, in order."""
        return np.array([a.upper for a in self.inputs])

    @property
    def safe(self) -> np.ndarray:
        """The command of every stop path (each input's safe value), in order."""
        return np.array([a.safe for a in self.inputs])

    def index(self, name: str) -> int:
        """Position of input ``name`` in the command vector.

        Parameters
        ----------
        name : str
            An input's name.
        """
        try:
            return self.names.index(name)
        except ValueError:
            raise InputError(f"no actuator {name!r} (the inputs are {', '.join(self.names)})") from None

    def check(self, u: Sequence[float] | np.ndarray) -> np.ndarray:
        """The command vector ``u`` as an array, each entry checked by its :meth:`Actuator.check`.

        Parameters
        ----------
        u : sequence of float
            One value per input, in order, each in its unit.
        """
        values = np.asarray(u, dtype=np.float64).reshape(-1)
        if values.size != self.size:
            raise InputError(f"a command needs {self.size} value(s) ({', '.join(self.names)}), got {values.size}")
        return np.array([a.check(v) for a, v in zip(self.inputs, values)])

    def project(self, u: np.ndarray) -> np.ndarray:
        """Projection of ``u`` onto the box of the bounds (the gradient-projection method's step; for an
        optimiser's iterate, not for a command to send, which :meth:`check` refuses when outside).

        Parameters
        ----------
        u : ndarray, shape (..., size)
            Commands, the inputs along the last axis.
        """
        return np.clip(u, self.lower, self.upper)


def stimulation_actuator(u_max: float = 1.0) -> Actuator:
    """The quadriceps' normalised stimulation in ``[0, u_max]`` (``u_max`` from the participant's current limit).

    Parameters
    ----------
    u_max : float
        Largest normalised stimulation, in (0, 1] [-].
    """
    if not 0.0 < u_max <= 1.0:
        raise InputError(f"`u_max` must be in (0, 1], got {u_max!r}")
    return Actuator("stim", "-", 0.0, float(u_max), 0.0, "normalised quadriceps stimulation (mA via I_thr, I_sat)")


def motor_actuator(motor: MotorParams) -> Actuator:
    """The knee motor's torque command in ``[-tau_max, tau_max]`` N m (positive extends the knee).

    Parameters
    ----------
    motor : MotorParams
        The motor (its torque bound).
    """
    t = motor.tau_max_Nm
    return Actuator("motor_Nm", "N m", -t, t, 0.0, "knee motor torque, positive extends the knee")


def stimulation_only(u_max: float = 1.0) -> Actuators:
    """The chapter's leg: stimulation alone.

    Parameters
    ----------
    u_max : float
        Largest normalised stimulation [-].
    """
    return Actuators((stimulation_actuator(u_max),))


def hybrid(motor: MotorParams, u_max: float = 1.0) -> Actuators:
    """The hybrid machine: stimulation, then the motor's torque.

    Parameters
    ----------
    motor : MotorParams
        The knee motor.
    u_max : float
        Largest normalised stimulation [-].
    """
    return Actuators((stimulation_actuator(u_max), motor_actuator(motor)))
