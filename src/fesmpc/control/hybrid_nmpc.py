"""The hybrid NMPC: one gradient-projection NMPC that shares the knee's work between the quadriceps and the
motor (``docs/hybrid.md``), and its motor-only form, the motor's tracking controller of ``switching-nmpc``."""

from __future__ import annotations

import math
import time
from typing import Literal

import numpy as np

from ..defaults import DT_S, HORIZON
from ..errors import InputError
from ..model import KneeModel, Participant
from ..model.actuators import Actuators
from ..model.motor import MotorParams
from ..model.params import PARAM_INDEX
from ._gpm_layout import D_GNORM, D_ITER, D_J, D_STEP, N_DIAG
from .base import DisturbanceSource, InvalidEstimateError, StepInfo, check_estimate
from .gpm import GradientProjection
from .hybrid_ocp import HybridOCP, HybridSolver
from .nmpc import check_reference
from .ocp import OCPDefinitionError, QuadraticCost
from .reference import ReferenceTrajectory

__all__ = ["HybridNMPC", "MotorNMPC", "DEFAULT_MOTOR_WEIGHT", "DEFAULT_HYBRID_FATIGUE_WEIGHT"]

_TAU = PARAM_INDEX["tau_d"]
#: Default weight on the motor's torque in units of its bound (``docs/hybrid.md``): with the participants'
#: ``R = 1``, holding the 15 lb load at 40 deg costs about as much on the motor alone as on the fresh muscle
#: alone, so the muscle does most of the work while it is fit and hands it over as it tires.
DEFAULT_MOTOR_WEIGHT = 1.0
#: Default weight on the predicted loss of fitness [J per unit of fitness].
DEFAULT_HYBRID_FATIGUE_WEIGHT = 50.0


class HybridNMPC:
    """Gradient-projection NMPC of the knee angle with both actuators of the hybrid machine.

    Every step: the fatigue observer's fitness and torque offset go into the model and the initial state; the
    steady-state target of the reference angle is the split of the holding torque between muscle and motor
    that costs least at rest, the fitness lost per second priced at ``fatigue_price``
    (``fesmpc.control._hybrid_target.static_split``); the OCP
    (:class:`~fesmpc.control.hybrid_ocp.HybridOCP`, the fitness a predicted state) is solved with ``method``
    from the shifted warm start, tracking that target.

    The price of fitness acts through the target, where it holds at rest: priced again over the horizon (the
    OCP's ``fatigue_weight``), the loss pulls the stimulation below the target at every step while the motor
    makes up only part of it, and the knee settles off its reference (0.21 deg with both at 50, P1, protocol
    ``hybrid``; 0.008 deg with the OCP's term 0), so the controller's OCP leaves it at 0 unless asked.

    Parameters
    ----------
    ocp : HybridOCP
        The problem (model, motor, weights, bounds, horizon).
    observer : DisturbanceSource
        The fatigue observer (the session's estimator): the fitness and the torque offset.
    method : GradientProjection
        Solver options (iterations per step, step rule).
    fatigue_price : float
        Price of the fitness lost at rest in the target's split [J per unit of fitness], >= 0.
    """

    name = "hybrid-nmpc"

    def __init__(
        self,
        ocp: HybridOCP,
        observer: DisturbanceSource,
        method: GradientProjection | None = None,
        fatigue_price: float = 0.0,
    ) -> None:
        if getattr(observer, "kind", None) != "fatigue":
            raise OCPDefinitionError("the hybrid NMPC needs the fatigue observer (it predicts the fitness)")
        if not (isinstance(fatigue_price, (int, float)) and math.isfinite(fatigue_price) and fatigue_price >= 0):
            raise OCPDefinitionError(f"`fatigue_price` must be a finite number >= 0, got {fatigue_price!r}")
        self.fatigue_price = float(fatigue_price)
        self.ocp, self.observer = ocp, observer
        self.solver = HybridSolver(ocp, method)
        self.dt, self.horizon = ocp.dt, ocp.N
        self.actuators: Actuators = ocp.actuators
        self.motor: MotorParams = ocp.motor
        N, nu = ocp.N, ocp.nu
        self._x0 = self.solver.x0_buffer
        self._U = np.zeros((N, nu))
        self._xdes = np.zeros((N + 1, 3))
        self._udes = np.zeros((N + 1, nu))
        self._reference: ReferenceTrajectory | None = None
        self._warm = False
        self._held = math.nan
        self._t = 0.0
        self._diag = np.full(N_DIAG, math.nan)
        from . import _hybrid_target

        self._split = _hybrid_target.static_split
        self._cmd = np.zeros(nu)
        #: The steady-state target of the last step, ``(stim [-], motor_Nm [N m])`` (NaN before the first).
        self.target: tuple[float, float] = (math.nan, math.nan)

    @classmethod
    def for_participant(
        cls,
        participant: Participant,
        observer: DisturbanceSource,
        *,
        model: KneeModel | None = None,
        motor_weight: float = DEFAULT_MOTOR_WEIGHT,
        fatigue_weight: float = DEFAULT_HYBRID_FATIGUE_WEIGHT,
        horizon_fatigue_weight: float = 0.0,
        iterations: int = 2,
        step: Literal["adaptive", "bb", "newton"] = "adaptive",
        terminal_angle: float = math.radians(40.0),
        horizon: int = HORIZON,
        dt: float = DT_S,
        motor_only: bool = False,
    ) -> HybridNMPC:
        """The hybrid NMPC of ``participant``: its Q, R, P of ``terminal_angle`` (of the knee with the motor
        attached), its current limit and its ``[motor]``.

        Parameters
        ----------
        participant : Participant
            Model parameters, weights, stimulation limit and motor.
        observer : DisturbanceSource
            The fatigue observer.
        model : KneeModel, optional
            The controller's model of the leg (default: the participant's), its load included.
        motor_weight : float
            Weight on the motor's torque in units of its bound [-].
        fatigue_weight : float
            Price of the fitness lost at rest, in the target's split [J per unit of fitness].
        horizon_fatigue_weight : float
            The OCP's weight on the predicted loss of fitness over the horizon [J per unit of fitness] (see the
            class's notes: 0 keeps the knee on its reference).
        iterations : int
            Gradient iterations per control step [-].
        step : {"adaptive", "bb", "newton"}
            Step rule.
        terminal_angle : float
            Angle of the terminal weight's linearisation [rad].
        horizon : int
            Stages N [-].
        dt : float
            Control period [s].
        motor_only : bool
            The stimulation's box is ``[0, 0]``: the motor alone tracks (``switching-nmpc``'s motor controller).
        """
        model = model or KneeModel(participant.params)
        attached = KneeModel(participant.motor.attached(model.params))
        P = attached.terminal_weight(terminal_angle, participant.Q, participant.R)
        ocp = HybridOCP(
            model,
            participant.motor,
            QuadraticCost(participant.Q, participant.R, P),
            motor_weight=motor_weight,
            fatigue_weight=horizon_fatigue_weight,
            u_max=0.0 if motor_only else min(1.0, participant.stimulation.u_max),
            horizon=horizon,
            dt=dt,
        )
        kind = MotorNMPC if motor_only else cls
        return kind(ocp, observer, GradientProjection(max_iter=iterations, step=step), fatigue_weight)

    # ------------------------------------------------------------------ Controller interface
    def reset(self) -> None:
        """Forget the warm start and the adapted step sizes."""
        self._warm = False
        self.solver.reset_line_search()

    def set_reference(self, reference: ReferenceTrajectory) -> None:
        """Use ``reference`` from now on.

        Parameters
        ----------
        reference : ReferenceTrajectory
            Sampled at the control period, with at least ``horizon`` stages of look-ahead.
        """
        check_reference(reference, self.ocp.N, self.dt)
        self._reference = reference
        self._held = math.nan

    def warmup(self) -> None:
        """Run the solver and the target once (loading the compiled kernels)."""
        m = self.ocp.model
        theta = m.rest_angle * 0.5
        a, tau = self._target(theta, 1.0)
        xdes = np.tile([theta, 0.0, a], (self.ocp.N + 1, 1))
        udes = np.tile([a, tau], (self.ocp.N + 1, 1))
        self.solver.solve(np.array([m.rest_angle, 0.0, 0.0, 1.0]), xdes, udes)
        self.reset()

    def _target(self, theta: float, mu: float) -> tuple[float, float]:
        o = self.ocp
        a, tau = self._split(
            theta, mu, self.solver.p, o.cost.R, o.motor_weight, self.fatigue_price, o.motor.tau_max_Nm, o.u_max
        )
        return float(a), float(np.clip(tau, -o.motor.tau_max_Nm, o.motor.tau_max_Nm))

    def step(self, x_est: np.ndarray, k: int) -> np.ndarray:
        """The command ``(stim [-], motor_Nm [N m])`` for the estimate ``x_est`` at sample ``k``.

        Parameters
        ----------
        x_est : ndarray, shape (3,)
            State estimate ``[theta, omega, a]`` [rad, rad/s, -].
        k : int
            Sample index into the reference [-].
        """
        t0 = time.perf_counter()
        ref = self._reference
        if ref is None:
            raise OCPDefinitionError("the hybrid NMPC has no reference: call set_reference() first")
        check_estimate(x_est)
        if not ref.active[k]:
            self._warm = False
            self._cmd[:] = 0.0
            self._t = time.perf_counter() - t0
            return self._cmd.copy()
        tau_d, _, fitness = self.observer.model_disturbance()
        if not (math.isfinite(tau_d) and math.isfinite(fitness)):
            self._warm = False
            raise InvalidEstimateError(
                f"the fatigue observer's estimates must be finite, got torque offset {tau_d!r} N m, fitness {fitness!r}"
            )
        self.solver.p[_TAU] = tau_d
        x0 = self._x0
        x0[0], x0[1], x0[2], x0[3] = x_est[0], x_est[1], x_est[2], fitness
        theta = float(ref.xdes[k, 0])
        a, tau = self._target(theta, fitness)
        self.target = (a, tau)
        xdes, udes, scale = self._xdes, self._udes, self.solver.scale
        fresh = theta != self._held
        xdes[:, 0], xdes[:, 1], xdes[:, 2] = theta, 0.0, a
        udes[:, 0], udes[:, 1] = a / scale[0], tau / scale[1]
        self._held = theta
        U = self._U
        if self._warm:
            self._diag = self.solver.solve_inplace(xdes, udes, U, True, fresh)
        else:
            U[:] = udes[:-1]
            self._diag = self.solver.solve_inplace(xdes, udes, U, False, True)
            self._warm = True
        cmd = U[0] * scale
        self._t = time.perf_counter() - t0
        if not (math.isfinite(self._diag[D_J]) and np.all(np.isfinite(cmd))):  # never a frozen command: a failure
            self._warm = False
            raise InvalidEstimateError(
                f"the hybrid NMPC's solve is not finite (J = {self._diag[D_J]!r}, command {cmd})"
            )
        return self.actuators.project(cmd)

    def info(self) -> StepInfo:
        """Diagnostics of the last step."""
        d = self._diag
        return StepInfo(
            J=float(d[D_J]),
            iterations=0 if math.isnan(d[D_ITER]) else int(d[D_ITER]),
            grad_norm=float(d[D_GNORM]),
            step_size=float(d[D_STEP]),
            solve_time_s=self._t,
        )

    @property
    def predicted_inputs(self) -> np.ndarray:
        """Copy of the input trajectory over the horizon (N, nu), physical units."""
        return self._U * self.solver.scale

    def with_iterations(self, iterations: int) -> HybridNMPC:
        """A new controller like this one with ``iterations`` per step, started cold.

        Parameters
        ----------
        iterations : int
            Gradient iterations per control step [-].
        """
        if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
            raise InputError(f"`iterations` must be an integer >= 1, got {iterations!r}")
        from dataclasses import replace

        new = type(self)(self.ocp, self.observer, replace(self.solver.method, max_iter=iterations), self.fatigue_price)
        if self._reference is not None:
            new.set_reference(self._reference)
        return new


class MotorNMPC(HybridNMPC):
    """The hybrid NMPC with the stimulation held at 0 (its box ``[0, 0]``): the motor's torque [N m] alone
    tracks the angle, the muscle's decaying activation and its fitness in the prediction. The motor's
    tracking controller of fatigue-based switching (``switching-nmpc``).

    Parameters
    ----------
    ocp : HybridOCP
        The problem, its stimulation's box ``[0, 0]`` (``u_max = 0``) or held at the stimulation sent
        (:meth:`hold_stimulation`).
    observer : DisturbanceSource
        The fatigue observer.
    method : GradientProjection
        Solver options.
    fatigue_price : float
        As for :class:`HybridNMPC`.
    """

    name = "motor-nmpc"

    def hold_stimulation(self, stim: float) -> None:
        """Predict with the stimulation held at ``stim`` [-] over the horizon (the stimulation the switching
        controller sends this step while the muscle lets go or takes over), not at 0.

        Parameters
        ----------
        stim : float
            Normalised stimulation sent this step, within the participant's limit [-].
        """
        s = float(stim)
        if not (math.isfinite(s) and 0.0 <= s <= 1.0):
            raise InputError(f"`stim` must be in [0, 1], got {stim!r}")
        self.solver.lo[0] = self.solver.hi[0] = s

    def reset(self) -> None:
        """Forget the warm start and the step sizes, and the stimulation held: its box is the OCP's again."""
        super().reset()
        acts = self.ocp.actuators
        self.solver.lo[0], self.solver.hi[0] = (
            acts.lower[0] / self.solver.scale[0],
            acts.upper[0] / self.solver.scale[0],
        )

    def step(self, x_est: np.ndarray, k: int) -> float:  # type: ignore[override]
        """The motor's torque [N m] for the estimate ``x_est`` at sample ``k``.

        Parameters
        ----------
        x_est : ndarray, shape (3,)
            State estimate ``[theta, omega, a]`` [rad, rad/s, -].
        k : int
            Sample index into the reference [-].
        """
        return float(super().step(x_est, k)[1])
