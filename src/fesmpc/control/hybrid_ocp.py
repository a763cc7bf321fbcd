"""The hybrid (FES + motor) optimal control problem and its gradient-projection solver.

Both inputs of the hybrid knee in one OCP (``docs/hybrid.md``): the normalised stimulation and the motor's
torque, a box on each (the projection onto the product of the boxes keeps the gradient-projection method as
it is), the fitness ``mu`` a state of the prediction, and the cost

    J = sum_k dt/2 (l(x_k, u_k, k) + l(x_{k+1}, u_k, k+1)) + e_N' P e_N + fatigue_weight (mu_0 - mu_N)
    l(x, u, k) = e' Q e + R (u_stim - udes_stim)^2 + motor_weight ((u_motor - udes_motor) / tau_max)^2

on the states' error ``e = [theta, omega, a] - xdes``. The motor's torque is optimised in units of its bound
(``u_motor / tau_max`` in [-1, 1]), so that one gradient step moves both inputs by a comparable fraction of
their ranges; the API takes and returns N m. The three step rules of
:class:`~fesmpc.control.gpm.GradientProjection` apply unchanged (compiled, allocation-free kernels,
:mod:`fesmpc.control._hgpm_kernels`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ..defaults import DT_S, HORIZON
from ..model import KneeModel
from ..model.actuators import Actuator, Actuators, hybrid, motor_actuator
from ..model.motor import MotorParams
from ..model.symbolic import HILL
from .gpm import GradientProjection, OCPSolution, SolveStatus, pack_options
from .ocp import OCPDefinitionError, QuadraticCost, check_dt, check_horizon

__all__ = ["HybridOCP", "HybridSolver"]


@dataclass(frozen=True)
class HybridOCP:
    """The discrete OCP of the hybrid knee, solved at every step of the hybrid NMPC.

    Parameters
    ----------
    model : KneeModel
        The controller's model of the leg (without the motor; its load on the arm included).
    motor : MotorParams
        The knee motor (its torque bound is the box of the second input; its reflected inertia and friction
        enter the dynamics). A torque lag of the drive is not modelled by the OCP.
    cost : QuadraticCost
        ``Q`` and ``P`` on ``[theta, omega, a]``, and ``R``, the weight on the stimulation's error [-].
    motor_weight : float
        Weight on the motor's torque error in units of its bound, ``((tau - tau_des) / tau_max)^2`` [-];
        finite and > 0. Against ``R`` and ``fatigue_weight`` it sets how much the muscle works.
    fatigue_weight : float
        Weight on the predicted loss of fitness over the horizon [J per unit of fitness], >= 0.
    u_max : float
        Upper bound of the normalised stimulation (the participant's current limit), in [0, 1]; 0 holds the
        stimulation off (the motor alone tracks).
    horizon : int
        Stages N.
    dt : float
        Stage length = control period [s].
    """

    model: KneeModel
    motor: MotorParams
    cost: QuadraticCost
    motor_weight: float = 1.0
    fatigue_weight: float = 0.0
    u_max: float = 1.0
    horizon: int = HORIZON
    dt: float = DT_S

    def __post_init__(self) -> None:
        if not isinstance(self.model, KneeModel):
            raise OCPDefinitionError(f"`model` must be a KneeModel, got {type(self.model).__name__}")
        if self.model.muscle is not HILL:
            raise OCPDefinitionError(
                f"the hybrid OCP has the Hill muscle's kernels only, got muscle {self.model.muscle.name!r}"
            )
        if not isinstance(self.motor, MotorParams):
            raise OCPDefinitionError(f"`motor` must be MotorParams, got {type(self.motor).__name__}")
        for name in ("motor_weight", "fatigue_weight"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0.0:
                raise OCPDefinitionError(f"`{name}` must be a finite number >= 0, got {v!r}")
        if self.motor_weight == 0.0:
            raise OCPDefinitionError("`motor_weight` must be > 0 (0 would leave the motor's torque free), got 0")
        if not (math.isfinite(self.u_max) and 0.0 <= self.u_max <= 1.0):
            raise OCPDefinitionError(f"`u_max` must be in [0, 1] (0: the motor alone), got {self.u_max!r}")
        check_horizon(self.horizon)
        check_dt(self.dt, self.model.params.Ta)

    @property
    def N(self) -> int:
        """Number of stages."""
        return int(self.horizon)

    @property
    def nx(self) -> int:
        """States of the controller's model ``[theta, omega, a, mu]``."""
        return 4

    @property
    def actuators(self) -> Actuators:
        """The inputs, in the order of the columns of ``U``: ``stim`` [-], ``motor_Nm`` [N m]."""
        if self.u_max == 0.0:  # the motor alone: the stimulation's box collapsed at its safe value
            held = Actuator("stim", "-", 0.0, 0.0, 0.0, "normalised quadriceps stimulation, held off")
            return Actuators((held, motor_actuator(self.motor)))
        return hybrid(self.motor, self.u_max)

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return self.actuators.size

    @property
    def scale(self) -> np.ndarray:
        """Physical units per unit of the optimisation's variable, per input (1 and ``tau_max``)."""
        return np.array([1.0, self.motor.tau_max_Nm])

    @property
    def weights(self) -> np.ndarray:
        """The input weights on the normalised variables, ``[R, motor_weight]``."""
        return np.array([self.cost.R, float(self.motor_weight)])

    @property
    def p(self) -> np.ndarray:
        """The hybrid model's parameter vector (the fatigue rates, then the motor's parameters)."""
        return np.concatenate([self.model.fatigue_p(fatigue=True), self.motor.vector()])

    @property
    def T(self) -> float:
        """Horizon length [s]."""
        return self.N * self.dt

    def check_references(self, xdes: np.ndarray, udes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Validate ``xdes (N+1, 3)`` and ``udes (N+1, nu)`` (physical units); return contiguous float arrays.

        Parameters
        ----------
        xdes : array_like, shape (N + 1, 3)
            State reference ``[theta [rad], omega [rad/s], a [-]]`` per stage.
        udes : array_like, shape (N + 1, nu)
            Input reference per stage (stimulation [-], motor torque [N m]).
        """
        xdes = np.ascontiguousarray(xdes, dtype=np.float64)
        udes = np.ascontiguousarray(udes, dtype=np.float64)
        if xdes.shape != (self.N + 1, 3):
            raise OCPDefinitionError(f"`xdes` must have shape ({self.N + 1}, 3), got {xdes.shape}")
        if udes.shape != (self.N + 1, self.nu):
            raise OCPDefinitionError(f"`udes` must have shape ({self.N + 1}, {self.nu}), got {udes.shape}")
        if not (np.all(np.isfinite(xdes)) and np.all(np.isfinite(udes))):
            raise OCPDefinitionError("references `xdes`, `udes` must be finite")
        return xdes, udes


class HybridSolver:
    """Gradient-projection solver of one :class:`HybridOCP`, its workspace allocated once.

    Parameters
    ----------
    ocp : HybridOCP
        The problem.
    method : GradientProjection
        Options (the same as the one-input solver's).
    """

    def __init__(self, ocp: HybridOCP, method: GradientProjection | None = None) -> None:
        from . import _gpm_layout as lay, _hgpm_kernels as k

        self.ocp, self._k, self._lay = ocp, k, lay
        N, nu = ocp.N, ocp.nu
        self._ws = np.zeros(k.workspace_size(N, nu))
        self._opt = np.zeros(lay.N_OPT)
        self._lss = np.zeros(lay.N_LSS)
        self._diag = np.zeros(lay.N_DIAG)
        #: The initial-state buffer ``[theta, omega, a, mu]`` (the controller writes its estimate here).
        self.x0_buffer = np.zeros(4)
        self.p = np.array(ocp.p, dtype=np.float64)  # own copy: an observer updates its disturbance in place
        self._Q = np.array(ocp.cost.Q, dtype=np.float64, order="C")
        self._P = np.array(ocp.cost.P, dtype=np.float64, order="C")
        self.scale = ocp.scale
        self._R = ocp.weights
        acts = ocp.actuators
        self.lo, self.hi = acts.lower / self.scale, acts.upper / self.scale
        self.set_method(method or GradientProjection())
        self.reset_line_search()

    def set_method(self, method: GradientProjection) -> None:
        """Change the options (no rebuilding).

        Parameters
        ----------
        method : GradientProjection
            The new options.
        """
        self.method = method
        pack_options(method, self._opt, self.ocp.dt, self.ocp.fatigue_weight)

    def set_terminal_weight(self, P: np.ndarray) -> None:
        """Replace the terminal weight on ``[theta, omega, a]`` in place.

        Parameters
        ----------
        P : ndarray, shape (3, 3)
            The new weight.
        """
        self._P[...] = P

    def reset_line_search(self) -> None:
        """Forget the adapted step-size interval and the last Barzilai-Borwein step."""
        lay, m, s = self._lay, self.method, self._lss
        s[lay.S_LO], s[lay.S_MID], s[lay.S_HI] = (
            m.ls_init * (1 - m.ls_interval),
            m.ls_init,
            m.ls_init * (1 + m.ls_interval),
        )
        s[lay.S_FIT] = m.ls_init
        s[lay.S_BB] = m.bb_init
        V = self._k.workspace_views(self._ws, self.ocp.N, self.ocp.nu)[1]
        V[3][:] = 0.0
        V[4][:] = 0.0

    def solve_inplace(
        self, xdes: np.ndarray, udes_n: np.ndarray, U_n: np.ndarray, shift: bool = False, fresh: bool = True
    ) -> np.ndarray:
        """Fast path: iterate on the normalised inputs ``U_n`` (N, nu) in place from :attr:`x0_buffer`, with the
        normalised input reference ``udes_n`` (N+1, nu); validated contiguous arrays only. Returns the
        diagnostics (indices ``D_*`` of ``fesmpc.control._gpm_layout``), overwritten by the next call.

        Parameters
        ----------
        xdes : ndarray, shape (N+1, 3)
            State reference per stage [rad, rad/s, -].
        udes_n : ndarray, shape (N+1, nu)
            Input reference per stage, in units of ``scale``.
        U_n : ndarray, shape (N, nu)
            Warm start, overwritten with the optimised inputs (units of ``scale``).
        shift : bool
            First shift the warm start by one stage.
        fresh : bool
            The problem changed beyond the shift.
        """
        self._k.hgpm_solve(
            self.x0_buffer, U_n, xdes, udes_n, self.p, self._Q, self._P, self._R, self.lo, self.hi, self.scale,
            self._opt, self._lss, self._diag, self._ws, shift, fresh,
        )  # fmt: skip
        return self._diag

    def _check(self, x0: np.ndarray, U: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        x0 = np.ascontiguousarray(x0, dtype=np.float64)
        if x0.shape != (4,) or not np.all(np.isfinite(x0)):
            raise OCPDefinitionError(f"`x0` must be 4 finite numbers [theta, omega, a, mu], got {x0.tolist()}")
        if U is None:
            return x0, None
        U = np.ascontiguousarray(U, dtype=np.float64)
        if U.shape != (self.ocp.N, self.ocp.nu) or not np.all(np.isfinite(U)):
            raise OCPDefinitionError(f"`U` must be finite with shape ({self.ocp.N}, {self.ocp.nu}), got {U.shape}")
        return x0, U

    def solve(
        self, x0: np.ndarray, xdes: np.ndarray, udes: np.ndarray, U_init: np.ndarray | None = None
    ) -> OCPSolution:
        """Solve from ``x0`` with the references, starting at ``U_init`` (default ``udes[:-1]``).

        Parameters
        ----------
        x0 : ndarray, shape (4,)
            Initial state ``[theta [rad], omega [rad/s], a [-], mu [-]]``.
        xdes : ndarray, shape (N+1, 3)
            State reference per stage.
        udes : ndarray, shape (N+1, nu)
            Input reference per stage (stimulation [-], motor torque [N m]).
        U_init : ndarray, shape (N, nu), optional
            Warm start in physical units.

        Returns
        -------
        OCPSolution
            ``u`` (N, nu) in physical units; ``x`` (N+1, 4).
        """
        x0, U0 = self._check(x0, U_init)
        xdes, udes = self.ocp.check_references(xdes, udes)
        U = (udes[:-1] if U0 is None else U0) / self.scale
        t0 = time.perf_counter()
        self.x0_buffer[:] = x0
        d = self.solve_inplace(xdes, udes / self.scale, U)
        elapsed = time.perf_counter() - t0
        lay = self._lay
        if d[lay.D_CONV]:
            status = SolveStatus.CONVERGED
        elif self.method.tol is None:
            status = {lay.NT_SMALL: SolveStatus.STOPPED_EARLY, lay.NT_NO_DECREASE: SolveStatus.NO_DECREASE}.get(
                int(d[lay.D_STOP]), SolveStatus.FIXED_ITERATIONS
            )
        else:
            status = SolveStatus.MAX_ITER
        return OCPSolution(
            u=U * self.scale,
            x=self.predict(x0, U * self.scale),
            J=float(d[lay.D_J]),
            J_initial=float(d[lay.D_J0]),
            iterations=int(d[lay.D_ITER]),
            grad_norm=float(d[lay.D_GNORM]),
            step=float(d[lay.D_STEP]),
            status=status,
            solve_time_s=elapsed,
        )

    def cost_and_gradient(
        self, x0: np.ndarray, xdes: np.ndarray, udes: np.ndarray, U: np.ndarray
    ) -> tuple[float, np.ndarray]:
        """J at ``U`` and its exact gradient ``dJ/dU`` (N, nu) in physical units (per unit of stimulation, per
        N m), by the adjoint of the Heun map.

        Parameters
        ----------
        x0 : ndarray, shape (4,)
            Initial state.
        xdes : ndarray, shape (N+1, 3)
            State reference per stage.
        udes : ndarray, shape (N+1, nu)
            Input reference per stage.
        U : ndarray, shape (N, nu)
            Inputs (stimulation [-], motor torque [N m]).
        """
        x0, checked = self._check(x0, U)
        xdes, udes = self.ocp.check_references(xdes, udes)
        assert checked is not None
        U = checked
        G = np.empty_like(U)
        J = self._k.gradient(
            x0, U / self.scale, xdes, udes / self.scale, self.p, self._Q, self._P, self._R,
            self.ocp.fatigue_weight, self.ocp.dt, self.scale, self._ws, G,
        )  # fmt: skip
        return float(J), G / self.scale

    def predict(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """States (N+1, 4) the controller's Heun model predicts under ``U`` (physical units).

        Parameters
        ----------
        x0 : ndarray, shape (4,)
            Initial state.
        U : ndarray, shape (N, nu)
            Inputs (stimulation [-], motor torque [N m]).
        """
        x0, checked = self._check(x0, U)
        assert checked is not None
        U = checked
        X = np.empty((self.ocp.N + 1, 4))
        self._k.simulate(x0, U / self.scale, self.p, self.ocp.dt, self.scale, X, np.empty((4, 4)))
        return X
