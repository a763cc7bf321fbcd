"""The NMPC controller: the gradient-projection solver applied in a receding horizon."""

from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import Literal

import numpy as np

from ..defaults import DT_S, HORIZON
from ..model import KneeModel, Participant
from ..model.kernels import bind
from ..model.params import PARAM_INDEX
from .base import DisturbanceSource, InvalidEstimateError, StepInfo, check_estimate
from .gpm import GPMSolver, GradientProjection
from .ocp import OCP, InputBox, OCPDefinitionError, QuadraticCost
from .reference import ReferenceTrajectory

__all__ = ["NMPC", "check_reference"]

_TAU, _MU = PARAM_INDEX["tau_d"], PARAM_INDEX["mu"]


def check_reference(reference: ReferenceTrajectory, horizon: int, dt: float) -> None:
    """Refuse a reference with fewer than ``horizon`` stages of look-ahead, or sampled at another period than
    the controller's ``dt`` [s].

    Parameters
    ----------
    reference : ReferenceTrajectory
        The reference.
    horizon : int
        The controller's stages N [-].
    dt : float
        The controller's period [s].
    """
    if reference.horizon < horizon:
        raise OCPDefinitionError(f"reference provides {reference.horizon} horizon stages, NMPC needs {horizon}")
    if abs(reference.dt - dt) > 1e-12:
        raise OCPDefinitionError(f"reference sampled at dt = {reference.dt} s, NMPC runs at {dt} s")


class NMPC:
    """Gradient-projection NMPC of the knee angle.

    Parameters
    ----------
    model : KneeModel
        The controller's model.
    cost : QuadraticCost
        ``Q``, ``R`` and the terminal weight ``P``.
    bounds : InputBox
        Bounds on the normalised stimulation (the upper bound is the participant's current limit).
    horizon : int
        Stages N (0.5 s at 100 Hz: 50).
    dt : float
        Control period [s].
    method : GradientProjection
        Solver options; ``max_iter`` gradient iterations per control step in real-time mode.
    terminal : {"fixed", "per_reference"}
        ``"fixed"``: the given ``P`` for every reference (the chapter: P of 40 deg). ``"per_reference"``:
        P recomputed from the CARE at the reference angle of the last stage of the horizon.
    preview : bool
        True: the reference is evaluated at every stage of the horizon (the controller sees reference
        changes up to a horizon ahead). False (the chapter's and GRAMPC's setting): the reference at the
        current time is held constant over the horizon.
    observer : DisturbanceSource or None
        None: the chapter's NMPC. An observer (:class:`~fesmpc.estimation.DisturbanceEKF`, which must also be
        the session's estimator): every step, the controller's model takes its estimated torque offset (and
        fitness), and the steady-state target (equilibrium activation and input of each reference angle) is
        recomputed under them, so the angle is held without offset (offset-free NMPC). With the ``"fatigue"``
        observer the model has the fitness as a fourth state, predicted over the horizon from the estimate.
    fatigue_weight : float or None
        Weight on the predicted loss of fitness over the horizon [J per unit of fitness] (the 4-state problem,
        :class:`~fesmpc.control.ocp.OCP`); needs the fatigue observer, and is 0 with it by default (track only,
        knowing the fitness).
    """

    name = "nmpc"

    def __init__(
        self,
        model: KneeModel,
        cost: QuadraticCost,
        bounds: InputBox | None = None,
        horizon: int = HORIZON,
        dt: float = DT_S,
        method: GradientProjection | None = None,
        terminal: Literal["fixed", "per_reference"] = "fixed",
        preview: bool = False,
        observer: DisturbanceSource | None = None,
        fatigue_weight: float | None = None,
    ) -> None:
        if terminal not in ("fixed", "per_reference"):
            raise OCPDefinitionError(f"`terminal` must be 'fixed' or 'per_reference', got {terminal!r}")
        kind = None if observer is None else observer.kind
        if observer is not None and kind not in ("offset", "fatigue"):
            raise OCPDefinitionError(f"`observer` must be an offset or fatigue observer, got {observer!r}")
        if fatigue_weight is not None and kind != "fatigue":
            raise OCPDefinitionError(
                "`fatigue_weight` needs the fatigue observer (the controller must know the "
                "fitness to weigh its loss): use observer 'fatigue', or drop the weight"
            )
        if kind == "fatigue" and fatigue_weight is None:
            fatigue_weight = 0.0
        self.observer = observer
        self.fatigue_weight = fatigue_weight
        self.ocp = OCP(model, cost, bounds or InputBox(), horizon, dt, fatigue_weight)
        self.model = model
        self.dt = float(dt)
        #: Stages of the reference read beyond the current sample: the OCP's N.
        self.horizon = self.ocp.N
        self.terminal = terminal
        self.preview = bool(preview)
        self.solver = GPMSolver(self.ocp, method)
        N = self.ocp.N
        self._xhold = np.zeros((N + 1, 3))  # the current reference held over the horizon (preview off)
        self._uhold = np.zeros(N + 1)
        self._held_k = -1
        self._x0 = self.solver.x0_buffer
        self._u = np.zeros(self.ocp.N)
        self._P_cache: dict[float, np.ndarray] = {}
        self._P_angle = math.nan
        self._reference: ReferenceTrajectory | None = None
        self._entering: list[bool] = []
        self._warm = False
        self._t_solve = 0.0
        self._diag = np.full(self.solver._k.N_DIAG, math.nan)
        if observer is not None:  # the target recomputed under the estimated disturbance, every step
            self._targets = bind("fesmpc.control._target_kernels", model.muscle).targets
            self._xtarget = np.zeros((N + 1, 3))
            self._utarget = np.zeros(N + 1)

    @classmethod
    def for_participant(
        cls,
        participant: Participant,
        *,
        model: KneeModel | None = None,
        terminal_angle: float = math.radians(40.0),
        iterations: int = 2,
        step: Literal["adaptive", "bb", "newton"] = "adaptive",
        horizon: int = HORIZON,
        dt: float = DT_S,
        terminal: Literal["fixed", "per_reference"] = "fixed",
        preview: bool = False,
        observer: DisturbanceSource | None = None,
        fatigue_weight: float | None = None,
    ) -> NMPC:
        """The chapter's NMPC for ``participant``: its Q, R, P of ``terminal_angle``, bounds from its current
        limit, ``iterations`` gradient iterations per step.

        Parameters
        ----------
        participant : Participant
            Model parameters, weights ``Q``, ``R`` and stimulation limit.
        model : KneeModel, optional
            The controller's model (default: the participant's).
        terminal_angle : float
            Angle at which the terminal weight P is linearised [rad].
        iterations : int
            Gradient iterations per control step [-].
        step : {"adaptive", "bb", "newton"}
            Step rule (see :class:`~fesmpc.control.gpm.GradientProjection`).
        horizon : int
            Stages N [-].
        dt : float
            Control period [s].
        terminal : {"fixed", "per_reference"}
            As for :class:`NMPC`.
        preview : bool
            As for :class:`NMPC`.
        observer : DisturbanceSource or None
            As for :class:`NMPC`.
        fatigue_weight : float or None
            As for :class:`NMPC`.
        """
        model = model or KneeModel(participant.params)
        P = model.terminal_weight(terminal_angle, participant.Q, participant.R)
        cost = QuadraticCost(participant.Q, participant.R, P)
        bounds = InputBox(0.0, min(1.0, participant.stimulation.u_max))
        method = GradientProjection(max_iter=iterations, step=step)
        return cls(model, cost, bounds, horizon, dt, method, terminal, preview, observer, fatigue_weight)

    # ------------------------------------------------------------------ Controller interface
    def reset(self) -> None:
        """Forget the warm start and the adapted step sizes."""
        self._warm = False
        self.solver.reset_line_search()

    def set_reference(self, reference: ReferenceTrajectory) -> None:
        """Use ``reference`` from now on (no rebuilding; the warm start is kept).

        Parameters
        ----------
        reference : ReferenceTrajectory
            Sampled at the control period, with at least ``horizon`` stages of look-ahead.
        """
        check_reference(reference, self.ocp.N, self.dt)
        if self.observer is not None:
            self.observer.check_references(reference.angles)
        self._reference = reference
        self._held_k = -1
        # per sample: whether a new reference value enters the end of the (previewed) horizon, so the problem
        # changes beyond the shift (a plain list: read every step, cheaper than indexing the array)
        N = self.ocp.N
        theta = reference.xdes[:, 0]
        self._entering = [True] + [bool(theta[k + N] != theta[k + N - 1]) for k in range(1, len(theta) - N)]

    def warmup(self) -> None:
        """Run the solver once (loading the compiled kernels), so that the first real-time step is not late."""
        N = self.ocp.N
        theta = self.model.rest_angle
        a, _ = self.model.equilibrium(theta * 0.5)
        xdes = np.tile([theta * 0.5, 0.0, a], (N + 1, 1))
        x0 = np.array([theta, 0.0, 0.0, 1.0][: self.ocp.nx])
        self.solver.solve(x0, xdes, np.full(N + 1, a))
        if self.observer is not None:
            self._targets(xdes, np.zeros(N + 1), self.solver.p, self.ocp.bounds.upper)
        self.solver.reset_line_search()
        self._warm = False

    def set_method(self, method: GradientProjection) -> None:
        """Change the solver options (e.g. the number of iterations) at run time.

        Parameters
        ----------
        method : GradientProjection
            The new options.
        """
        self.solver.set_method(method)

    def _update_terminal(self, theta_N: float) -> None:
        if theta_N == self._P_angle:
            return
        P = self._P_cache.get(theta_N)
        if P is None:
            cost = self.ocp.cost
            P = self.model.terminal_weight(theta_N, cost.Q, cost.R)
            self._P_cache[theta_N] = P
        self.solver.set_terminal_weight(P)
        self._P_angle = theta_N

    def step(self, x_est: np.ndarray, k: int) -> float:
        """Normalised stimulation [-] for the state estimate ``x_est`` at sample ``k``.

        Parameters
        ----------
        x_est : ndarray, shape (3,)
            State estimate ``[theta, omega, a]`` [rad, rad/s, -].
        k : int
            Sample index into the reference [-] (time ``k * dt``).
        """
        t0 = time.perf_counter()
        ref = self._reference
        if ref is None:
            raise OCPDefinitionError("NMPC has no reference: call set_reference() first")
        check_estimate(x_est)
        if not ref.active[k]:
            self._warm = False
            self._diag[:] = math.nan
            self._t_solve = time.perf_counter() - t0
            return 0.0
        x0 = self._x0
        x0[0] = x_est[0]
        x0[1] = x_est[1]
        x0[2] = x_est[2]
        N = self.ocp.N
        if self.preview:
            xdes = ref.xdes[k : k + N + 1]
            udes = ref.udes[k : k + N + 1]
            # the problem changed beyond the shift: a new reference value entered the end of the horizon
            fresh = self._entering[k]
        else:
            xdes, udes = self._xhold, self._uhold
            held = self._held_k
            fresh = held < 0 or ref.xdes[held, 0] != ref.xdes[k, 0] or ref.udes[held] != ref.udes[k]
            if fresh:
                xdes[:] = ref.xdes[k]
                udes[:] = ref.udes[k]
                self._held_k = k
        if self.observer is not None:
            xdes, udes = self._observed_targets(xdes)
        if self.terminal == "per_reference":
            self._update_terminal(float(xdes[N, 0]))
        u = self._u
        if self._warm:
            self._diag = self.solver.solve_inplace(xdes, udes, u, True, fresh)
        else:
            u[:] = udes[:N]
            self._diag = self.solver.solve_inplace(xdes, udes, u, False, True)
            self._warm = True
        u0 = float(u[0])
        self._t_solve = time.perf_counter() - t0
        return u0

    def _observed_targets(self, xdes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Put the observer's estimates into the controller's model and the initial state, and recompute the
        target of each reference angle of ``xdes`` under them."""
        obs = self.observer
        assert obs is not None
        tau_d, mu, fitness = obs.model_disturbance()
        if not (math.isfinite(tau_d) and math.isfinite(mu)) or (self.ocp.nx == 4 and not math.isfinite(fitness)):
            self._warm = False
            raise InvalidEstimateError(
                f"the observer's estimates must be finite, got torque offset {tau_d!r} N m, fitness {fitness!r}"
            )
        p = self.solver.p
        p[_TAU] = tau_d - obs.motor_held_Nm  # on the hybrid knee the motor's torque is external to this model
        p[_MU] = mu  # the 4-state model's dynamics ignore it; its target is the equilibrium at this fitness
        if self.ocp.nx == 4:
            self._x0[3] = fitness
        xt, ut = self._xtarget, self._utarget
        xt[:, 0] = xdes[:, 0]
        self._targets(xt, ut, p, self.ocp.bounds.upper)
        return xt, ut

    def info(self) -> StepInfo:
        """Diagnostics of the last step."""
        k, d = self.solver._k, self._diag
        return StepInfo(
            J=float(d[k.D_J]),
            iterations=0 if math.isnan(d[k.D_ITER]) else int(d[k.D_ITER]),
            grad_norm=float(d[k.D_GNORM]),
            step_size=float(d[k.D_STEP]),
            solve_time_s=self._t_solve,
        )

    @property
    def predicted_inputs(self) -> np.ndarray:
        """Copy of the current input trajectory over the horizon."""
        return self._u.copy()

    def with_iterations(self, iterations: int) -> NMPC:
        """A new NMPC like this one but with ``iterations`` gradient iterations per step; this one is unchanged.

        The new controller has the same model, cost, bounds, horizon, options, observer and reference (if one
        is set),
        and starts cold: no warm start, the initial step sizes. To change this controller's iterations, use
        :meth:`set_method`.

        Parameters
        ----------
        iterations : int
            Gradient iterations per control step [-] (``max_iter`` of the solver options).
        """
        method = replace(self.solver.method, max_iter=iterations)
        new = NMPC(
            self.model,
            self.ocp.cost,
            self.ocp.bounds,
            self.ocp.N,
            self.dt,
            method,
            self.terminal,
            self.preview,
            self.observer,
            self.fatigue_weight,
        )
        if self._reference is not None:
            new.set_reference(self._reference)
        return new
