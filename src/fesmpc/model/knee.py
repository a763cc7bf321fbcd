"""The knee–quadriceps model: dynamics, Jacobians, equilibria, linearisation and the CARE terminal weight.

Conventions (see ``docs/model.md``): ``theta`` is the knee flexion angle [rad], 0 at full extension and about
pi/2 with the shank hanging; quadriceps torque extends the knee and so enters ``omega_dot`` with a minus sign.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.linalg
import scipy.optimize

from ..errors import InputError
from .kernels import load_kernels
from .params import KneeParams
from .symbolic import HILL, MuscleModel

__all__ = ["KneeModel", "Linearization", "UnreachableAngleError", "ModelDimensionError"]


class UnreachableAngleError(InputError):
    """The muscle cannot hold the requested angle (equilibrium activation outside [0, 1])."""


class ModelDimensionError(InputError):
    """An array passed to the model has the wrong shape."""


@dataclass(frozen=True)
class Linearization:
    """Linearisation ``d(dx)/dt = A dx + B du`` about an equilibrium.

    Attributes
    ----------
    theta : float
        Equilibrium knee angle [rad].
    a_eq : float
        Equilibrium activation [-].
    u_eq : float
        Equilibrium normalised stimulation [-] (equal to ``a_eq``).
    A : ndarray, shape (3, 3)
        State Jacobian [1/s and mixed units of x].
    B : ndarray, shape (3, 1)
        Input Jacobian.
    """

    theta: float
    a_eq: float
    u_eq: float
    A: np.ndarray
    B: np.ndarray

    @property
    def x_eq(self) -> np.ndarray:
        """Equilibrium state ``[theta, 0, a_eq]``."""
        return np.array([self.theta, 0.0, self.a_eq])


class KneeModel:
    """The controller's model of one leg.

    Parameters
    ----------
    params : KneeParams
        Physical parameters (a load on the machine arm is part of them, see :meth:`KneeParams.with_load`).
    muscle : MuscleModel
        Quadriceps torque model (default: the chapter's Hill-type model).
    extra : dict, optional
        Values of the muscle model's ``extra_params``.
    mu : float
        Muscle fitness assumed by the 3-state model (1 = fresh) [-].
    tau_d : float
        Constant external torque, positive toward flexion [N m].
    """

    nx = 3

    def __init__(
        self,
        params: KneeParams,
        muscle: MuscleModel = HILL,
        *,
        extra: dict[str, float] | None = None,
        mu: float = 1.0,
        tau_d: float = 0.0,
    ) -> None:
        if not isinstance(params, KneeParams):
            raise TypeError(f"`params` must be a KneeParams, got {type(params).__name__}")
        extra_values = muscle.extra_vector(extra)
        if not 0.0 < mu <= 1.0:
            raise InputError(f"`mu` must be in (0, 1], got {mu!r}")
        self.params = params
        self.muscle = muscle
        self.extra = dict(extra or {})
        self.mu = float(mu)
        self.tau_d = float(tau_d)
        self._k = load_kernels(muscle)
        base = params.vector(tau_d=tau_d, mu=mu)
        self.p = np.concatenate([base, extra_values])
        self.p.setflags(write=False)

    def __repr__(self) -> str:
        return f"KneeModel(muscle={self.muscle.name!r}, m_load={self.params.m_load} kg, mu={self.mu})"

    # ---------------------------------------------------------------- evaluation
    def _check_x(self, x: np.ndarray, n: int = 3) -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=np.float64)
        if x.shape != (n,):
            raise ModelDimensionError(f"`x` must have shape ({n},), got {x.shape}")
        return x

    def rhs(self, x: np.ndarray, u: float) -> np.ndarray:
        """Time derivative ``f(x, u)`` of the state ``x = [theta, omega, a]`` [rad/s, rad/s^2, 1/s].

        Parameters
        ----------
        x : array_like, shape (3,)
            State ``[theta [rad], omega [rad/s], a [-]]``.
        u : float
            Normalised stimulation [-].
        """
        out = np.empty(3)
        self._k.rhs3(self._check_x(x), float(u), self.p, out)
        return out

    def jacobians(self, x: np.ndarray, u: float) -> tuple[np.ndarray, np.ndarray]:
        """Derived Jacobians ``(df/dx (3, 3), df/du (3,))`` at ``(x, u)``.

        Parameters
        ----------
        x : array_like, shape (3,)
            State ``[theta [rad], omega [rad/s], a [-]]``.
        u : float
            Normalised stimulation [-].
        """
        out, A, B = np.empty(3), np.empty((3, 3)), np.empty(3)
        self._k.rhs_jac3(self._check_x(x), float(u), self.p, out, A, B)
        return A, B

    def fatigue_p(self, *, fatigue: bool = True) -> np.ndarray:
        """Parameter vector for the 4-state model (fatigue state evolving if ``fatigue``).

        Parameters
        ----------
        fatigue : bool, default True
            Whether the fitness evolves (the rates ``1/T_fat``, ``1/T_rec`` of the parameters) or stays put
            (rates 0).
        """
        base = self.params.vector(tau_d=self.tau_d, mu=1.0, fatigue=fatigue)
        return np.concatenate([base, self.p[len(base) :]])

    def rhs_fatigue(self, x: np.ndarray, u: float, *, fatigue: bool = True) -> np.ndarray:
        """``f(x, u)`` of the 4-state model ``x = [theta, omega, a, mu]``.

        Parameters
        ----------
        x : array_like, shape (4,)
            State ``[theta [rad], omega [rad/s], a [-], mu [-]]`` (``mu``: the fitness, 1 = fresh).
        u : float
            Normalised stimulation [-].
        fatigue : bool, default True
            Whether the fitness evolves (at the rates ``1/T_fat`` and ``1/T_rec`` of the parameters) or stays
            put (rates 0).
        """
        out = np.empty(4)
        self._k.rhs4(self._check_x(x, 4), float(u), self.fatigue_p(fatigue=fatigue), out)
        return out

    def jacobians_fatigue(self, x: np.ndarray, u: float, *, fatigue: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Derived Jacobians ``(df/dx (4, 4), df/du (4,))`` of the 4-state model.

        Parameters
        ----------
        x : array_like, shape (4,)
            State ``[theta [rad], omega [rad/s], a [-], mu [-]]`` (``mu``: the fitness, 1 = fresh).
        u : float
            Normalised stimulation [-].
        fatigue : bool, default True
            Whether the fitness evolves (at the rates ``1/T_fat`` and ``1/T_rec`` of the parameters) or stays
            put (rates 0).
        """
        out, A, B = np.empty(4), np.empty((4, 4)), np.empty(4)
        self._k.rhs_jac4(self._check_x(x, 4), float(u), self.fatigue_p(fatigue=fatigue), out, A, B)
        return A, B

    def muscle_torque(self, theta: float, omega: float, a: float) -> float:
        """Quadriceps extension torque at fitness ``mu = 1`` [N m] (the model's ``mu`` is not applied).

        Parameters
        ----------
        theta : float
            Knee flexion angle [rad] (0 = full extension).
        omega : float
            Knee angular velocity [rad/s] (positive toward flexion).
        a : float
            Muscle activation [-].
        """
        return float(self._k.muscle_torque(float(theta), float(omega), float(a), self.p))

    # ---------------------------------------------------------------- equilibria
    def _omega_dot(self, theta: float, a: float) -> float:
        return float(self.rhs(np.array([theta, 0.0, a]), a)[1])

    @cached_property
    def rest_angle(self) -> float:
        """Angle where the passive leg (a = 0) is in equilibrium [rad] (about 89.7 deg for P1)."""
        grid = np.linspace(0.0, np.pi, 361)
        vals = np.array([self._omega_dot(t, 0.0) for t in grid])
        # The resting equilibrium is stable: omega_dot changes sign from + (flexing) to - with theta.
        idx = np.nonzero((vals[:-1] > 0) & (vals[1:] <= 0))[0]
        if len(idx) == 0:
            raise UnreachableAngleError("the passive leg has no stable rest angle in [0, 180] deg")
        i = idx[0]
        return float(scipy.optimize.brentq(lambda t: self._omega_dot(t, 0.0), grid[i], grid[i + 1], xtol=1e-13))

    @cached_property
    def reachable_range(self) -> tuple[float, float]:
        """Angles the muscle can hold with an activation in [0, 1]: ``(theta_min, theta_max)`` [rad]."""
        theta_max = self.rest_angle
        full = lambda t: self._omega_dot(t, 1.0)  # noqa: E731
        if full(0.0) <= 0.0:
            return 0.0, theta_max
        grid = np.linspace(0.0, theta_max, 181)
        vals = np.array([full(t) for t in grid])
        idx = np.nonzero((vals[:-1] > 0) & (vals[1:] <= 0))[0]
        if len(idx) == 0:
            return theta_max, theta_max
        i = idx[-1]
        return float(scipy.optimize.brentq(full, grid[i], grid[i + 1], xtol=1e-13)), theta_max

    def equilibrium(self, theta: float) -> tuple[float, float]:
        """Equilibrium ``(a_eq, u_eq)`` holding the knee still at ``theta`` [rad].

        Parameters
        ----------
        theta : float
            Knee flexion angle [rad] (0 = full extension).

        Raises
        ------
        UnreachableAngleError
            If no activation in [0, 1] holds ``theta``; the message gives the reachable range.
        """
        theta = float(theta)
        if not np.isfinite(theta):
            raise UnreachableAngleError(f"angle must be finite, got {theta}")
        f0, f1 = self._omega_dot(theta, 0.0), self._omega_dot(theta, 1.0)
        if abs(f0) <= 1e-9:  # the rest angle [rad/s^2]: held without stimulation (up to rounding)
            return 0.0, 0.0
        if np.sign(f0) == np.sign(f1) or f0 < 0.0:
            lo, hi = np.rad2deg(self.reachable_range)
            raise UnreachableAngleError(
                f"the muscle cannot hold {np.rad2deg(theta):.3f} deg (equilibrium activation outside [0, 1]); "
                f"reachable range for this participant and load: {lo:.2f} to {hi:.2f} deg"
            )
        a = float(scipy.optimize.brentq(lambda s: self._omega_dot(theta, s), 0.0, 1.0, xtol=1e-15, rtol=1e-15))
        return a, a

    def linearize(self, theta: float) -> Linearization:
        """Linearise about the equilibrium at ``theta`` [rad] (``omega = 0``, ``a = u = a_eq``).

        Parameters
        ----------
        theta : float
            Knee flexion angle [rad] (0 = full extension); :meth:`equilibrium` raises
            ``UnreachableAngleError`` if the muscle cannot hold it.
        """
        a_eq, u_eq = self.equilibrium(theta)
        A, B = self.jacobians(np.array([theta, 0.0, a_eq]), u_eq)
        return Linearization(theta=float(theta), a_eq=a_eq, u_eq=u_eq, A=A, B=B.reshape(3, 1))

    def terminal_weight(self, theta: float, Q: np.ndarray, R: float | np.ndarray) -> np.ndarray:
        """Solution ``P`` of the continuous algebraic Riccati equation at the equilibrium of ``theta`` [rad].

        ``A'P + PA - P B R^-1 B' P + Q = 0`` (scipy.linalg.solve_continuous_are).

        Parameters
        ----------
        theta : float
            Knee flexion angle of the equilibrium [rad] (0 = full extension).
        Q : array_like, shape (3, 3)
            State weight (on ``[theta, omega, a]`` in rad, rad/s, -).
        R : float or array_like, shape (1, 1)
            Input weight (on the normalised stimulation, -).
        """
        lin = self.linearize(theta)
        Q = np.asarray(Q, dtype=float)
        R = np.atleast_2d(np.asarray(R, dtype=float))
        P = scipy.linalg.solve_continuous_are(lin.A, lin.B, Q, R)
        return 0.5 * (P + P.T)
