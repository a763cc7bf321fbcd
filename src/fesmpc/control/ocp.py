"""The optimal control problem of the NMPC (docs/nmpc.md): model, weights, bounds, horizon."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..defaults import DT_S, HORIZON
from ..errors import InputError
from ..model import KneeModel

__all__ = ["HORIZON", "DT_S", "QuadraticCost", "InputBox", "OCP", "OCPDefinitionError", "check_horizon", "check_dt"]


class OCPDefinitionError(InputError):
    """The OCP's horizon, sampling time, weights or bounds make no sense."""


def check_horizon(horizon: object) -> None:
    """Refuse a horizon that is not an integer number of stages in [2, 10000].

    Parameters
    ----------
    horizon : int
        Stages N [-].
    """
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or not 2 <= horizon <= 10_000:
        raise OCPDefinitionError(f"`horizon` must be an integer in [2, 10000] stages, got {horizon!r}")


def check_dt(dt: float, Ta: float) -> None:
    """Refuse a stage length outside [1e-5, 1] s, or too long for Heun's method at the activation time
    constant ``Ta`` (it must be at most ``Ta / 2``).

    Parameters
    ----------
    dt : float
        Stage length [s].
    Ta : float
        The model's activation time constant [s].
    """
    if not (np.isfinite(dt) and 1e-5 <= dt <= 1.0):
        raise OCPDefinitionError(f"`dt` must be in [1e-5, 1] s, got {dt!r}")
    # Heun is only stable for dt well below the fastest time constant of the model
    if dt > 0.5 * Ta:
        raise OCPDefinitionError(
            f"`dt` = {dt} s is too long for the activation time constant Ta = {Ta} s (need dt <= Ta/2 = {Ta / 2:g} s)"
        )


def _matrix(name: str, value: np.ndarray, nx: int) -> np.ndarray:
    m = np.asarray(value, dtype=float)
    if m.shape == (nx,):
        m = np.diag(m)
    if m.shape != (nx, nx):
        raise OCPDefinitionError(f"`{name}` must have shape ({nx}, {nx}) or ({nx},), got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise OCPDefinitionError(f"`{name}` must be finite")
    if not np.allclose(m, m.T, rtol=0, atol=1e-12 * max(1.0, np.abs(m).max())):
        raise OCPDefinitionError(f"`{name}` must be symmetric")
    if np.linalg.eigvalsh(m).min() < -1e-10 * max(1.0, np.abs(m).max()):
        raise OCPDefinitionError(f"`{name}` must be positive semidefinite")
    m = np.ascontiguousarray(m)
    m.setflags(write=False)
    return m


@dataclass(frozen=True)
class QuadraticCost:
    """Weights of the NMPC's cost: stage weight ``Q``, input weight ``R`` > 0, terminal weight ``P``.

    The stage cost is ``(x - x_des)' Q (x - x_des) + R (u - u_des)^2`` and the terminal cost
    ``(x_N - x_des_N)' P (x_N - x_des_N)``, on the state ``x = [theta, omega, a]`` of the controller's model
    (``docs/nmpc.md``).

    Parameters
    ----------
    Q : array_like, shape (3, 3) or (3,)
        Stage weight on the state error (in rad, rad/s and the activation's unit, -); a vector is its diagonal.
        Symmetric positive semidefinite; stored as a read-only (3, 3) array.
    R : float
        Weight on the error of the normalised stimulation ``u - u_des`` (-); finite and > 0.
    P : array_like, shape (3, 3) or (3,)
        Terminal weight on the state error at the end of the horizon, like ``Q``.
    """

    Q: np.ndarray
    R: float
    P: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "Q", _matrix("Q", self.Q, 3))
        object.__setattr__(self, "P", _matrix("P", self.P, 3))
        if not (np.isfinite(self.R) and float(self.R) > 0):
            raise OCPDefinitionError(f"`R` must be a finite number > 0, got {self.R!r}")
        object.__setattr__(self, "R", float(self.R))


@dataclass(frozen=True)
class InputBox:
    """Bounds on the normalised stimulation, ``lower <= u <= upper`` with ``0 <= lower < upper <= 1``.

    Parameters
    ----------
    lower : float, default 0.0
        Smallest normalised stimulation [-] (0: no stimulation).
    upper : float, default 1.0
        Largest normalised stimulation [-] (1: the saturation current; a participant's NMPC uses the bound
        of its current limit, ``min(1, stimulation.u_max)``).
    """

    lower: float = 0.0
    upper: float = 1.0

    def __post_init__(self) -> None:
        lo, hi = float(self.lower), float(self.upper)
        if not (np.isfinite(lo) and np.isfinite(hi) and 0.0 <= lo < hi <= 1.0):
            raise OCPDefinitionError(f"input bounds must satisfy 0 <= lower < upper <= 1, got [{lo}, {hi}]")


@dataclass(frozen=True)
class OCP:
    """The discrete OCP solved at every control step.

    Parameters
    ----------
    model : KneeModel
        The controller's model.
    cost : QuadraticCost
        Weights.
    bounds : InputBox
        Input bounds.
    horizon : int
        Number of stages N (the chapter: 50).
    dt : float
        Stage length = control period [s] (the chapter: 0.01).
    fatigue_weight : float or None
        None (the chapter): the 3-state model ``[theta, omega, a]``, the fitness a parameter. A number >= 0:
        the 4-state model ``[theta, omega, a, mu]`` with the fitness evolving by the participant's fatigue
        dynamics over the horizon, and ``fatigue_weight * (mu_0 - mu_N)`` added to the cost (the predicted
        loss of fitness over the horizon; in units of J per unit of fitness).
    """

    model: KneeModel
    cost: QuadraticCost
    bounds: InputBox = field(default_factory=InputBox)
    horizon: int = HORIZON
    dt: float = DT_S
    fatigue_weight: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.model, KneeModel):
            raise OCPDefinitionError(f"`model` must be a KneeModel, got {type(self.model).__name__}")
        check_horizon(self.horizon)
        check_dt(self.dt, self.model.params.Ta)
        if self.fatigue_weight is not None and not (np.isfinite(self.fatigue_weight) and self.fatigue_weight >= 0):
            raise OCPDefinitionError(
                f"`fatigue_weight` must be None or a finite number >= 0, got {self.fatigue_weight!r}"
            )

    @property
    def N(self) -> int:
        """Number of stages."""
        return int(self.horizon)

    @property
    def nx(self) -> int:
        """States of the controller's model: 3, or 4 with the fitness (``fatigue_weight`` set)."""
        return 3 if self.fatigue_weight is None else 4

    @property
    def p(self) -> np.ndarray:
        """The parameter vector of the controller's model (with the fatigue rates for the 4-state model)."""
        return self.model.p if self.fatigue_weight is None else self.model.fatigue_p(fatigue=True)

    @property
    def T(self) -> float:
        """Horizon length [s]."""
        return self.N * self.dt

    def check_references(self, xdes: np.ndarray, udes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Validate per-stage references ``xdes (N+1, 3)`` and ``udes (N+1,)``; return contiguous float arrays.

        Parameters
        ----------
        xdes : array_like, shape (N + 1, 3)
            State reference ``[theta [rad], omega [rad/s], a [-]]`` of each stage.
        udes : array_like, shape (N + 1,)
            Reference of the normalised stimulation [-] of each stage.

        Raises
        ------
        OCPDefinitionError
            If a shape is wrong or a value is not finite.
        """
        xdes = np.ascontiguousarray(xdes, dtype=np.float64)
        udes = np.ascontiguousarray(udes, dtype=np.float64)
        if xdes.shape != (self.N + 1, 3):
            raise OCPDefinitionError(f"`xdes` must have shape ({self.N + 1}, 3), got {xdes.shape}")
        if udes.shape != (self.N + 1,):
            raise OCPDefinitionError(f"`udes` must have shape ({self.N + 1},), got {udes.shape}")
        if not (np.all(np.isfinite(xdes)) and np.all(np.isfinite(udes))):
            raise OCPDefinitionError("references `xdes`, `udes` must be finite")
        return xdes, udes
