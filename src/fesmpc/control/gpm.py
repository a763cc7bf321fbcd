"""The gradient-projection solver of the OCP (GRAMPC-style), compiled with numba.

``GPMSolver(ocp, method)`` allocates its workspace once; ``solve`` runs the iterations on a warm start with no
allocation inside the kernels. ``solve_ocp`` is the functional entry point (in the spirit of ``solve_ivp``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import Enum
from types import ModuleType
from typing import Literal

import numpy as np

from ..model.kernels import bind
from ..model.symbolic import HILL, MuscleModel
from .ocp import OCP, OCPDefinitionError

__all__ = [
    "GradientProjection",
    "SolveStatus",
    "OCPSolution",
    "GPMSolver",
    "solve_ocp",
    "METHODS",
    "solver_kernels",
    "STEP_RULES",
    "pack_options",
    "initial_step_sizes",
]

#: The step rules, in the order of the kernel's method numbers.
STEP_RULES: tuple[str, ...] = ("adaptive", "bb", "newton")

_STAGES3 = "fesmpc.control._gpm_stages3"
#: The solver's kernel modules that depend on the stages, each after the ones it imports, with the modules of
#: this family (the stages first) that it imports: bound in this order, each to the bound copies of those.
#: ``fesmpc.control._gpm_layout`` (plain indices, the same for every problem) is never bound.
_SOLVER_MODULES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("fesmpc.control._gpm_common", (_STAGES3,)),
    ("fesmpc.control._gpm_first_order", (_STAGES3, "fesmpc.control._gpm_common")),
    ("fesmpc.control._gpm_newton", (_STAGES3, "fesmpc.control._gpm_common")),
    (
        "fesmpc.control._gpm_kernels",
        (_STAGES3, "fesmpc.control._gpm_common", "fesmpc.control._gpm_first_order", "fesmpc.control._gpm_newton"),
    ),
)


def solver_kernels(muscle: MuscleModel = HILL, nx: int = 3) -> ModuleType:
    """The compiled solver for ``muscle``: the iterations (:mod:`fesmpc.control._gpm_kernels` and the step
    rules it calls) bound to the stages of the 3-state model (the chapter's) or of the
    4-state model with the fitness.

    Parameters
    ----------
    muscle : MuscleModel
        Source of the model's generated kernels.
    nx : {3, 4}
        States of the controller's model.
    """
    if nx not in (3, 4):
        raise OCPDefinitionError(f"the solver has 3- and 4-state problems, not {nx!r}")
    stages = bind(f"fesmpc.control._gpm_stages{nx}", muscle)
    bound = {_STAGES3: stages.__name__}  # each module of the family by the name of its copy for this problem
    module = stages
    for name, imports in _SOLVER_MODULES:
        swaps = {old: bound[old] for old in imports if bound[old] != old}
        module = bind(name, imports=swaps)
        bound[name] = module.__name__
    return module


@dataclass(frozen=True)
class GradientProjection:
    """Options of the gradient-projection method (change them with ``dataclasses.replace``).

    Parameters
    ----------
    max_iter : int
        Gradient iterations per call: exactly this many in real-time mode (``tol=None``), at most this many
        in offline mode.
    tol : float or None
        Offline mode: stop when the norm of the projected gradient (per unit time, GRAMPC's ``dH/du``
        scaling) is at most ``tol``. ``None``: real-time mode.
    step : {"adaptive", "bb", "newton"}
        Step rule: GRAMPC's adaptive line search (three trial steps, quadratic fit, interval adapted
        across iterations and control steps), the Barzilai-Borwein step, or a second-order step: projected
        Gauss-Newton (the exact discrete OCP linearised stage by stage, its exact quadratic cost, minimised
        within the input box by a primal-dual active set with a Riccati sweep per guess), then a backtracking
        line search on the true cost along its projection arc (the cost never rises beyond the rounding of J);
        where that step finds no decrease, the Gauss-Newton Cauchy step along the gradient. Offline mode,
        ``"adaptive"``: near
        the optimum the cost changes of the trial steps fall below the rounding of J, the line search sees no
        decrease and shrinks its interval; once it has shrunk to ``ls_min`` and still sees none (collapsed),
        the remaining iterations take Barzilai-Borwein steps, so that ``tol`` is reached (real-time mode is
        unaffected).
    ls_init : float
        Middle trial step of the initial line-search interval [-].
    ls_interval : float
        Half-width of the trial interval relative to its middle [-]: trials at ``mid*(1-f), mid, mid*(1+f)``.
    ls_adapt : float
        Factor by which the interval moves when the fitted step lies at its edge [-].
    ls_tol : float
        Fraction of the interval width that counts as "at the edge" [-].
    ls_min, ls_max : float
        Limits of the trial steps [-].
    bb_init, bb_min, bb_max : float
        First Barzilai-Borwein step and its limits [-].
    bb_first : {"cauchy", "pair"}
        The BB rule's first iteration after a change of the problem (a new reference entering the horizon, a
        cold start; ``fresh`` of :meth:`GPMSolver.solve_inplace`): the Gauss-Newton Cauchy step (the step
        along the gradient that minimises the Gauss-Newton model, from one linearised pass: no model
        evaluation), or, as before, the BB2 quotient of the pair left by the previous control step, which then
        spans two different problems: its quotient is no curvature of either, the steps collapse and stay
        tiny (+49 % closed-loop cost at one iteration per step in ``fesmpc bench``; kept for comparison).
    newton_sigma : float
        Newton rule: Armijo's constant of the line search, in (0, 0.5) [-].
    newton_trials : int
        Newton rule, real-time mode: most trial steps of the backtracking (1, 1/2, 1/4, ...) [-]. Two by
        default: a Gauss-Newton step that needs more halvings is rare (a change of the active set far from the
        optimum), and each trial costs a simulation, which the worst control steps would pay (the 99th
        percentile of the step time); without a decrease the Cauchy step gets as many, and without one either
        the control step keeps its inputs and stops (``SolveStatus.NO_DECREASE``). Offline mode backtracks up
        to 30 halvings, then goes on with Barzilai-Borwein steps.
    newton_du_tol : float
        Newton rule, real-time mode: the iterations stop once a Gauss-Newton step would change no input by more
        than this [-], in units of the normalised stimulation (the step is not taken). The default, 1e-6 of the
        input range, is three orders below what a stimulator resolves (about 1e-3: 1 us of pulse width,
        0.1 mA); iterating further changes the closed-loop cost by less than 1e-8 relative in ``fesmpc bench``,
        and without the test the converged control steps spend an iteration and a simulation on steps lost in
        the rounding of J (the 99th percentile of the solver's step time, each step's fastest of three
        repeats, was 1.6 times its median at 5 and 10 iterations; with the test 1.13). It bounds the step
        declined, not the distance to the optimum, which is about as small where the iterations converge
        quadratically. 0: iterate until no decrease is predicted.
    """

    max_iter: int = 2
    tol: float | None = None
    step: Literal["adaptive", "bb", "newton"] = "adaptive"
    ls_init: float = 1e-2
    ls_interval: float = 0.85
    ls_adapt: float = 1.5
    ls_tol: float = 0.1
    ls_min: float = 1e-10
    ls_max: float = 1.0
    bb_init: float = 1e-2
    bb_min: float = 1e-10
    bb_max: float = 1.0
    bb_first: Literal["cauchy", "pair"] = "cauchy"
    newton_sigma: float = 1e-4
    newton_trials: int = 2
    newton_du_tol: float = 1e-6

    def __post_init__(self) -> None:
        if isinstance(self.max_iter, bool) or not isinstance(self.max_iter, (int, np.integer)) or self.max_iter < 1:
            raise OCPDefinitionError(f"`max_iter` must be an integer >= 1, got {self.max_iter!r}")
        if self.tol is not None and not (np.isfinite(self.tol) and self.tol > 0):
            raise OCPDefinitionError(f"`tol` must be None or a number > 0, got {self.tol!r}")
        if self.step not in STEP_RULES:
            raise OCPDefinitionError(f"`step` must be one of {', '.join(STEP_RULES)}, got {self.step!r}")
        if self.bb_first not in ("cauchy", "pair"):
            raise OCPDefinitionError(f"`bb_first` must be 'cauchy' or 'pair', got {self.bb_first!r}")
        if not 0 < self.newton_sigma < 0.5:
            raise OCPDefinitionError(f"`newton_sigma` must be in (0, 0.5), got {self.newton_sigma!r}")
        if (
            isinstance(self.newton_trials, bool)
            or not isinstance(self.newton_trials, (int, np.integer))
            or not 1 <= self.newton_trials <= 60
        ):
            raise OCPDefinitionError(f"`newton_trials` must be an integer in [1, 60], got {self.newton_trials!r}")
        if not 0 < self.ls_interval < 1:
            raise OCPDefinitionError(f"`ls_interval` must be in (0, 1), got {self.ls_interval!r}")
        if not self.ls_adapt > 1:
            raise OCPDefinitionError(f"`ls_adapt` must be > 1, got {self.ls_adapt!r}")
        if not (
            isinstance(self.newton_du_tol, (int, float, np.floating))
            and not isinstance(self.newton_du_tol, bool)
            and 0.0 <= self.newton_du_tol < 1.0
        ):
            raise OCPDefinitionError(
                f"`newton_du_tol` must be a number in [0, 1) [normalised stimulation], got {self.newton_du_tol!r}"
            )
        if not 0 < self.ls_tol < 0.5:
            raise OCPDefinitionError(f"`ls_tol` must be in (0, 0.5), got {self.ls_tol!r}")
        for lo, mid, hi, name in (
            (self.ls_min, self.ls_init, self.ls_max, "ls"),
            (self.bb_min, self.bb_init, self.bb_max, "bb"),
        ):
            if not 0 < lo <= mid <= hi:
                raise OCPDefinitionError(f"need 0 < {name}_min <= {name}_init <= {name}_max, got {lo}, {mid}, {hi}")


class SolveStatus(Enum):
    """Outcome of a solve; each value says what to do about it."""

    CONVERGED = "converged: projected gradient norm below tol"
    FIXED_ITERATIONS = "real-time mode: ran the fixed number of iterations"
    STOPPED_EARLY = (
        "real-time mode, Newton rule: converged before max_iter (its box-constrained step would move "
        "no input by more than newton_du_tol, or predicts no decrease)"
    )
    NO_DECREASE = (
        "real-time mode, Newton rule: stopped, no decrease of J found along its step or the gradient "
        "(the inputs are kept; the next control step tries again from there)"
    )
    MAX_ITER = "hit max_iter before tol; increase max_iter or warm-start"


@dataclass(frozen=True)
class OCPSolution:
    """Result of one solve.

    Attributes
    ----------
    u : ndarray, shape (N,)
        Optimised normalised stimulation over the horizon [-].
    x : ndarray, shape (N+1, nx)
        Predicted states under ``u`` (``nx``: 3, or 4 with the fitness).
    J : float
        The cost of ``u``: exactly the discrete J that is minimised.
    J_initial : float
        Cost of the (projected) warm start.
    iterations : int
        Gradient iterations done.
    grad_norm : float
        Projected-gradient norm (per unit time) at the last iterate whose gradient was computed.
    step : float
        Last step size.
    status : SolveStatus
        Outcome.
    solve_time_s : float
        Wall time of the solve [s].
    """

    u: np.ndarray
    x: np.ndarray
    J: float
    J_initial: float
    iterations: int
    grad_norm: float
    step: float
    status: SolveStatus
    solve_time_s: float


def pack_options(method: GradientProjection, opt: np.ndarray, dt: float, fatigue_weight: float) -> None:
    """Write ``method``'s settings, the stage length ``dt`` [s] and the weight on the loss of fitness into the
    kernels' options vector ``opt`` (the indices of ``fesmpc.control._gpm_layout``, the same for every
    problem; the bounds and the input weight are the problem's own).

    Parameters
    ----------
    method : GradientProjection
        The options.
    opt : ndarray
        The options vector, written in place.
    dt : float
        Stage length [s].
    fatigue_weight : float
        Weight on the predicted loss of fitness [J per unit of fitness].
    """
    from . import _gpm_layout as k

    m, o = method, opt
    o[k.O_DT], o[k.O_MAXIT], o[k.O_WFAT] = dt, m.max_iter, fatigue_weight
    o[k.O_TOL] = -1.0 if m.tol is None else m.tol
    o[k.O_METHOD] = STEP_RULES.index(m.step)
    o[k.O_NT_SIGMA], o[k.O_NT_TRIALS], o[k.O_NT_DUTOL] = m.newton_sigma, m.newton_trials, m.newton_du_tol
    o[k.O_BB_CAUCHY] = 1.0 if m.bb_first == "cauchy" else 0.0
    o[k.O_LS_MIN], o[k.O_LS_MAX], o[k.O_LS_ADAPT], o[k.O_LS_TOL] = m.ls_min, m.ls_max, m.ls_adapt, m.ls_tol
    o[k.O_LS_INIT], o[k.O_LS_IVL] = m.ls_init, m.ls_interval
    o[k.O_BB_MIN], o[k.O_BB_MAX] = m.bb_min, m.bb_max


def initial_step_sizes(method: GradientProjection, lss: np.ndarray) -> None:
    """Write ``method``'s initial line-search interval and Barzilai-Borwein step into the step-size state
    ``lss`` (in place).

    Parameters
    ----------
    method : GradientProjection
        The options.
    lss : ndarray
        The step-size state (the ``S_*`` indices of ``fesmpc.control._gpm_layout``).
    """
    from . import _gpm_layout as k

    m, s = method, lss
    s[k.S_LO], s[k.S_MID], s[k.S_HI] = m.ls_init * (1 - m.ls_interval), m.ls_init, m.ls_init * (1 + m.ls_interval)
    s[k.S_FIT] = m.ls_init
    s[k.S_BB] = m.bb_init


class GPMSolver:
    """Gradient-projection solver bound to one OCP, with a preallocated workspace.

    Parameters
    ----------
    ocp : OCP
        The problem.
    method : GradientProjection
        Options.
    """

    def __init__(self, ocp: OCP, method: GradientProjection | None = None) -> None:
        self.ocp = ocp
        self.method = method or GradientProjection()
        self._k: ModuleType = solver_kernels(ocp.model.muscle, ocp.nx)
        k = self._k
        N = ocp.N
        self._ws_flat = np.zeros(k.workspace_size(N))
        self._ws = k.workspace_views(self._ws_flat, N)
        self._S = np.zeros(k.N_S)
        self._x0 = self._S[k.S_X0 : k.S_OPT]
        self._opt = self._S[k.S_OPT : k.S_LSS]
        self._lss = self._S[k.S_LSS : k.S_DIAG]
        self._diag = self._S[k.S_DIAG : k.N_S]
        self.nx = ocp.nx
        self._X = np.zeros((N + 1, self.nx))
        self.p = np.array(ocp.p, dtype=np.float64)  # own copy: an observer updates its disturbances in place
        self._Q = np.array(ocp.cost.Q, dtype=np.float64, order="C")
        self._P = np.array(ocp.cost.P, dtype=np.float64, order="C")  # own copy: replaceable per reference
        self.set_method(self.method)
        self.reset_line_search()

    def set_method(self, method: GradientProjection) -> None:
        """Change the options (no rebuilding).

        Parameters
        ----------
        method : GradientProjection
            The new options.
        """
        k, o = self._k, self._opt
        self.method = method
        pack_options(method, o, self.ocp.dt, self.ocp.fatigue_weight or 0.0)
        o[k.O_UMIN], o[k.O_UMAX], o[k.O_R] = self.ocp.bounds.lower, self.ocp.bounds.upper, self.ocp.cost.R

    def set_terminal_weight(self, P: np.ndarray) -> None:
        """Replace the terminal weight in place (e.g. P re-linearised at a new reference).

        Parameters
        ----------
        P : ndarray, shape (3, 3)
            Terminal weight on ``[theta, omega, a]`` (J per squared state; states in rad, rad/s, -).
        """
        self._P[...] = P

    def reset_line_search(self) -> None:
        """Forget the adapted step-size interval and the last Barzilai-Borwein step."""
        initial_step_sizes(self.method, self._lss)
        V = self._ws[4]
        V[3][:] = 0.0  # previous iterate and direction of the Barzilai-Borwein pair
        V[4][:] = 0.0

    @property
    def line_search_state(self) -> np.ndarray:
        """Copy of the persistent step-size state ``[low, mid, high, last fit, last BB step]``."""
        return self._lss.copy()

    def _check_x0(self, x0: np.ndarray) -> np.ndarray:
        x0 = np.ascontiguousarray(x0, dtype=np.float64)
        if x0.shape != (self.nx,):
            raise OCPDefinitionError(f"`x0` must have shape ({self.nx},) (the model's states), got {x0.shape}")
        if not np.all(np.isfinite(x0)):
            raise OCPDefinitionError(f"`x0` must be finite, got {x0.tolist()}")
        return x0

    @property
    def x0_buffer(self) -> np.ndarray:
        """The solver's initial-state buffer (``nx``,): the controller writes the estimate here before
        :meth:`solve_inplace` (saves a copy per step)."""
        return self._x0

    def solve_inplace(
        self, xdes: np.ndarray, udes: np.ndarray, u: np.ndarray, shift: bool = False, fresh: bool = True
    ) -> np.ndarray:
        """Fast path for the controller: iterate on ``u`` (contiguous float64, shape (N,)) in place, from the
        state in :attr:`x0_buffer`.

        Inputs must already be validated contiguous float64 arrays. Returns the diagnostics vector (indices
        ``D_*`` of the kernel module); it is overwritten by the next call.

        Parameters
        ----------
        xdes : ndarray, shape (N+1, 3)
            State reference per stage [rad, rad/s, -].
        udes : ndarray, shape (N+1,)
            Input reference per stage [-].
        u : ndarray, shape (N,)
            Warm start, overwritten with the optimised normalised stimulation [-].
        shift : bool
            First shift the warm start by one sample (last input held).
        fresh : bool
            The problem changed beyond the shift (a new reference entered the horizon, a cold start): the BB
            rule's first iteration takes the Gauss-Newton Cauchy step (``bb_first="cauchy"``). False: the
            previous control step's problem, shifted, with a new initial state.
        """
        self._k.gpm_solve(self._S, u, xdes, udes, self.p, self._Q, self._P, self._ws_flat, shift, fresh)
        return self._diag

    def solve(
        self, x0: np.ndarray, xdes: np.ndarray, udes: np.ndarray, u_init: np.ndarray | float | None = None
    ) -> OCPSolution:
        """Solve from ``x0`` with references ``xdes``, ``udes`` starting at ``u_init``.

        Parameters
        ----------
        x0 : ndarray, shape (nx,)
            Initial state ``[theta, omega, a]`` [rad, rad/s, -] (and the fitness ``mu`` [-] for the 4-state
            problem).
        xdes : ndarray, shape (N+1, 3)
            State reference per stage [rad, rad/s, -].
        udes : ndarray, shape (N+1,)
            Input reference per stage [-].
        u_init : ndarray, shape (N,), or float, optional
            Warm start [-]; default ``udes[:-1]`` (the equilibrium input); a scalar is held over the horizon.
        """
        x0 = self._check_x0(x0)
        xdes, udes = self.ocp.check_references(xdes, udes)
        N = self.ocp.N
        if u_init is None:
            u = udes[:-1].copy()
        else:
            u = np.array(np.broadcast_to(np.asarray(u_init, dtype=np.float64), (N,)), dtype=np.float64)
            if not np.all(np.isfinite(u)):
                raise OCPDefinitionError("`u_init` must be finite")
        t0 = time.perf_counter()
        self._x0[:] = x0
        d = self.solve_inplace(xdes, udes, u)
        elapsed = time.perf_counter() - t0
        k = self._k
        self._k.simulate(x0, u, self.p, self.ocp.dt, self._X)
        iters = int(d[k.D_ITER])
        if d[k.D_CONV]:
            status = SolveStatus.CONVERGED
        elif self.method.tol is None:
            status = {k.NT_SMALL: SolveStatus.STOPPED_EARLY, k.NT_NO_DECREASE: SolveStatus.NO_DECREASE}.get(
                int(d[k.D_STOP]), SolveStatus.FIXED_ITERATIONS
            )
        else:
            status = SolveStatus.MAX_ITER
        return OCPSolution(
            u=u,
            x=self._X.copy(),
            J=float(d[k.D_J]),
            J_initial=float(d[k.D_J0]),
            iterations=iters,
            grad_norm=float(d[k.D_GNORM]),
            step=float(d[k.D_STEP]),
            status=status,
            solve_time_s=elapsed,
        )

    def cost_and_gradient(
        self, x0: np.ndarray, xdes: np.ndarray, udes: np.ndarray, u: np.ndarray
    ) -> tuple[float, np.ndarray]:
        """The discrete J at ``u`` and its exact gradient ``dJ/du`` (adjoint of the Heun map).

        Parameters
        ----------
        x0 : ndarray, shape (nx,)
            Initial state ``[theta, omega, a]`` [rad, rad/s, -] (and the fitness ``mu`` [-] for the 4-state
            problem).
        xdes : ndarray, shape (N+1, 3)
            State reference per stage [rad, rad/s, -].
        udes : ndarray, shape (N+1,)
            Input reference per stage [-].
        u : ndarray, shape (N,)
            Normalised stimulation per stage [-].
        """
        x0 = self._check_x0(x0)
        xdes, udes = self.ocp.check_references(xdes, udes)
        u = np.ascontiguousarray(u, dtype=np.float64)
        if u.shape != (self.ocp.N,):
            raise OCPDefinitionError(f"`u` must have shape ({self.ocp.N},), got {u.shape}")
        g = np.empty(self.ocp.N)
        X, J1, J2 = self._ws[0], self._ws[2], self._ws[3]
        J = self._k.gradient(
            x0,
            u,
            xdes,
            udes,
            self.p,
            self._Q,
            self._P,
            self.ocp.cost.R,
            self.ocp.fatigue_weight or 0.0,
            self.ocp.dt,
            X,
            J1,
            J2,
            g,
        )
        return float(J), g

    def predict(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """States (N+1, ``nx``) predicted by the controller's Heun model under ``u``.

        Parameters
        ----------
        x0 : ndarray, shape (nx,)
            Initial state ``[theta, omega, a]`` [rad, rad/s, -] (and the fitness ``mu`` [-] for the 4-state
            problem).
        u : ndarray, shape (N,)
            Normalised stimulation per stage [-], held over each stage.
        """
        X = np.empty((self.ocp.N + 1, self.nx))
        self._k.simulate(self._check_x0(x0), np.ascontiguousarray(u, dtype=np.float64), self.p, self.ocp.dt, X)
        return X


#: Solvers by name for :func:`solve_ocp` (any class taking ``(ocp, options)`` with a ``solve`` may be added).
METHODS: dict[str, type] = {"gpm": GPMSolver}


def solve_ocp(
    ocp: OCP,
    x0: np.ndarray,
    xdes: np.ndarray,
    udes: np.ndarray,
    *,
    method: str | type = "gpm",
    options: GradientProjection | None = None,
    warm_start: np.ndarray | float | None = None,
) -> OCPSolution:
    """Solve one OCP (offline use), in the spirit of ``scipy.integrate.solve_ivp``.

    Parameters
    ----------
    ocp : OCP
        The problem.
    x0 : ndarray, shape (nx,)
        Initial state ``[theta, omega, a]`` [rad, rad/s, -] (and the fitness ``mu`` [-] for the 4-state
        problem).
    xdes : ndarray, shape (N+1, 3)
        State reference per stage [rad, rad/s, -].
    udes : ndarray, shape (N+1,)
        Input reference per stage [-].
    method : str or type
        A name in ``fesmpc.control.gpm.METHODS`` (``"gpm"``: :class:`~fesmpc.GPMSolver`) or a solver class
        taking ``(ocp, options)``.
    options : GradientProjection, optional
        Solver options (default: offline mode, tol 1e-8).
    warm_start : ndarray or float, optional
        Initial inputs [-] (default: ``udes``).
    """
    cls = METHODS.get(method) if isinstance(method, str) else method
    if cls is None:
        raise ValueError(f"unknown method {method!r}; known: {', '.join(METHODS)}")
    return cls(ocp, options or GradientProjection(max_iter=5000, tol=1e-8)).solve(x0, xdes, udes, warm_start)
