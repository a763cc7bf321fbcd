"""An independent reference solver of the discrete NMPC problem: CasADi + IPOPT.

It solves exactly the optimal control problem of ``docs/nmpc.md``::

    min over u_0..u_{N-1} in [u_min, u_max]:
        J = sum_{k=0}^{N-1} dt/2 * ( l(x_k, u_k, k) + l(x_{k+1}, u_k, k+1) )
            + (x_N - xdes_N)' P (x_N - xdes_N)
        l(x, u, k) = (x - xdes_k)' Q (x - xdes_k) + R (u - udes_k)^2
        x_{k+1} = x_k + dt/2 * ( f(x_k, u_k) + f(x_k + dt*f(x_k, u_k), u_k) )    # Heun, input held
        x_0 given

by single shooting (the N inputs are the only decision variables, the states are eliminated by the Heun
recursion) with IPOPT and the exact Hessian. It serves as the optimality oracle of the tests of the
gradient-projection solver and as a timing baseline of the benchmarks.

The model is not written again here: the right-hand side ``f`` is the SymPy definition of
:func:`fesmpc.model.symbolic.knee_dynamics` turned into a CasADi expression with :func:`sympy.lambdify`, with
the parameter values of :attr:`KneeModel.p`. The NLP is built once per solver object; the initial state and
the references are parameters of the NLP, so repeated solves (closed loop, changing references) rebuild
nothing.

CasADi is an optional dependency (``pip install 'fesmpc[bench]'``); this module imports without it and
:class:`IpoptOCP` raises :class:`ImportError` when constructed.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import sympy as sp

from ..errors import InputError
from ..model.symbolic import knee_dynamics

ca: Any
try:  # optional dependency
    import casadi as ca
except ImportError:  # pragma: no cover - exercised only without casadi
    ca = None

if TYPE_CHECKING:  # pragma: no cover
    from ..model.knee import KneeModel

__all__ = ["NLPSolution", "IpoptOCP", "casadi_rhs"]

_CASADI_MISSING = "the IPOPT reference solver needs CasADi: pip install 'fesmpc[bench]'"


def _require_casadi() -> None:
    if ca is None:
        raise ImportError(_CASADI_MISSING)


@dataclass(frozen=True)
class NLPSolution:
    """Result of one :meth:`IpoptOCP.solve`.

    Attributes
    ----------
    u : ndarray, shape (N,)
        Optimal normalised stimulation ``u_0..u_{N-1}`` [-].
    J : float
        Cost of ``u`` (the discrete J of the module docstring) [-].
    x : ndarray, shape (N+1, 3)
        Predicted states ``x_0..x_N`` under ``u`` (Heun recursion): ``[theta, omega, a]`` [rad, rad/s, -].
    iterations : int
        IPOPT iterations.
    success : bool
        Whether IPOPT reported success (``Solve_Succeeded`` or ``Solved_To_Acceptable_Level``).
    status : str
        IPOPT's return status.
    solve_time_s : float
        Wall-clock time of the solver call (``time.perf_counter`` around it, CasADi overhead included) [s].
    lam_x : ndarray, shape (N,)
        Multipliers of the input bounds (CasADi sign convention: negative at an active lower bound,
        positive at an active upper bound; ``grad J + lam_x = 0`` at the optimum).
    warm_started : bool
        Whether the solve used IPOPT's warm-start initialisation (previous multipliers).
    """

    u: np.ndarray
    J: float
    x: np.ndarray
    iterations: int
    success: bool
    status: str
    solve_time_s: float
    lam_x: np.ndarray | None = None
    warm_started: bool = False


def casadi_rhs(model: KneeModel) -> Callable[[Any, Any], Any]:
    """The 3-state right-hand side of ``model`` as a CasADi function, derived from the SymPy definition.

    Parameters
    ----------
    model : KneeModel
        Model whose muscle (``model.muscle``) and parameter values (``model.p``, in the order of the symbolic
        model's ``params``) are used.

    Returns
    -------
    casadi.Function
        ``f(x (3,), u (1,)) -> xdot (3,)`` [rad/s, rad/s^2, 1/s]; callable with numbers (returns ``DM``) or
        with CasADi symbols (returns the expression).

    Raises
    ------
    ImportError
        If CasADi is not installed.
    """
    _require_casadi()
    sm = knee_dynamics(model.muscle, fatigue_state=False)
    p_values = np.asarray(model.p, dtype=float)
    if p_values.shape != (len(sm.params),):
        raise InputError(
            f"model.p has {p_values.size} entries but the symbolic model of muscle {model.muscle.name!r} "
            f"has {len(sm.params)} parameters"
        )
    cas_funcs = {
        "exp": ca.exp,
        "tanh": ca.tanh,
        "cos": ca.cos,
        "sin": ca.sin,
        "sqrt": ca.sqrt,
        "log": ca.log,
        "Abs": ca.fabs,
        "tan": ca.tan,
        "atan": ca.atan,
        "cosh": ca.cosh,
        "sinh": ca.sinh,
    }
    fn = sp.lambdify((*sm.states, sm.u, *sm.params), list(sm.f), modules=[cas_funcs, "math"])
    x = ca.SX.sym("x", 3)
    u = ca.SX.sym("u")
    p = ca.SX.sym("p", len(sm.params))
    exprs = fn(*ca.vertsplit(x), u, *ca.vertsplit(p))
    f_sym = ca.Function("f_sym", [x, u, p], [ca.vertcat(*[ca.SX(e) for e in exprs])])
    # Embed the parameter values as constants.
    f_num = f_sym(x, u, ca.DM(p_values))
    return ca.Function("knee_rhs", [x, u], [f_num], ["x", "u"], ["xdot"])


def _as_matrix(name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != shape:
        raise InputError(f"`{name}` must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"`{name}` must be finite")
    return arr


class IpoptOCP:
    """The discrete NMPC problem solved by IPOPT (single shooting, exact Hessian).

    Parameters
    ----------
    model : KneeModel
        The controller's 3-state model.
    N : int
        Number of stages of the horizon [-].
    dt : float
        Sample time (step of the Heun recursion) [s].
    Q : array_like, shape (3, 3)
        State weight of the stage cost (units 1/x_i x_j).
    R : float
        Input weight of the stage cost [-].
    P : array_like, shape (3, 3)
        Terminal weight (e.g. :meth:`KneeModel.terminal_weight`).
    u_min, u_max : float
        Bounds of the normalised stimulation [-].
    tol : float
        IPOPT's (scaled) convergence tolerance ``tol``.
    max_iter : int
        IPOPT's iteration limit.
    print_level : int
        IPOPT's print level (0 = silent).
    ipopt_options : dict, optional
        Further IPOPT options (names without the ``ipopt.`` prefix), overriding the defaults
        (``bound_relax_factor = 0``, so that the solution is the optimum of the unrelaxed bounds).
    formulation : {"single", "multiple"}
        ``"single"`` shooting: the N inputs are the only variables, the states are eliminated by the Heun
        recursion (dense N x N Hessian). ``"multiple"`` shooting: the states ``x_1..x_N`` are variables too,
        tied by the Heun steps as equality constraints (sparse Hessian; faster per iteration for N = 50).
        Both solve the same problem; the reported ``J`` and ``x`` are always those of the Heun recursion
        under the returned inputs.

    Notes
    -----
    Two IPOPT instances share the one NLP: a cold one (default initialisation) and, built on the first warm
    solve, a warm one (``warm_start_init_point yes``, bound pushes of ``1e-9``, ``mu_init = 1e-6``) fed with
    the multipliers of the previous solution. With ``"multiple"`` shooting the initial guess of the states is
    the simulation of the initial guess of the inputs (a feasible start). The references ``xdes`` (N+1, 3),
    ``udes`` (N+1,) and the initial state ``x0`` are NLP parameters; nothing is rebuilt between solves.

    An interior-point solution lies about ``mu / |multiplier|`` inside an active bound (up to ~1e-7 for
    weakly active stages at ``tol = 1e-10``): compare inputs with an absolute tolerance of ~1e-6, or compare J.

    Attributes
    ----------
    rhs : casadi.Function
        The model right-hand side ``f(x, u)`` used (see :func:`casadi_rhs`).
    N, dt, Q, R, P, u_min, u_max, formulation
        The settings, as validated.
    """

    def __init__(
        self,
        model: KneeModel,
        *,
        N: int = 50,
        dt: float = 0.01,
        Q: Any,
        R: Any,
        P: Any,
        u_min: float = 0.0,
        u_max: float = 1.0,
        tol: float = 1e-10,
        max_iter: int = 500,
        print_level: int = 0,
        ipopt_options: dict[str, Any] | None = None,
        formulation: str = "single",
    ) -> None:
        _require_casadi()
        if formulation not in ("single", "multiple"):
            raise InputError(f"`formulation` must be 'single' or 'multiple' (shooting), got {formulation!r}")
        if isinstance(N, bool) or not isinstance(N, (int, np.integer)) or N < 1:
            raise InputError(f"`N` must be a positive integer, got {N!r}")
        dt = float(dt)
        if not (np.isfinite(dt) and dt > 0.0):
            raise InputError(f"`dt` must be a positive finite number of seconds, got {dt!r}")
        u_min, u_max = float(u_min), float(u_max)
        if not (np.isfinite(u_min) and np.isfinite(u_max) and u_min < u_max):
            raise InputError(f"the bounds must be finite with u_min < u_max, got u_min={u_min}, u_max={u_max}")
        R_arr = np.asarray(R, dtype=float)
        if R_arr.size != 1 or not np.isfinite(R_arr).all():
            raise InputError(f"`R` must be a finite scalar, got shape {R_arr.shape}")
        self.model = model
        self.N = int(N)
        self.dt = dt
        self.Q = _as_matrix("Q", Q, (3, 3))
        self.R = float(R_arr.reshape(()))
        self.P = _as_matrix("P", P, (3, 3))
        self.u_min = u_min
        self.u_max = u_max
        self.formulation = formulation
        self._base_opts: dict[str, Any] = {
            "ipopt.print_level": int(print_level),
            "print_time": False,
            "ipopt.sb": "yes",
            "ipopt.tol": float(tol),
            "ipopt.max_iter": int(max_iter),
            "ipopt.bound_relax_factor": 0.0,
        }
        for k, v in (ipopt_options or {}).items():
            self._base_opts[k if k.startswith("ipopt.") else f"ipopt.{k}"] = v
        self._build()
        self._warm_solver: Any = None
        self._last_lam_x: np.ndarray | None = None  # full vector of the NLP variables
        self._last_lam_g: np.ndarray | None = None

    # ------------------------------------------------------------------------------------------ building
    def _build(self) -> None:
        N, dt = self.N, self.dt
        f = casadi_rhs(self.model)
        self.rhs = f
        xs = ca.SX.sym("x", 3)
        us = ca.SX.sym("u")
        k1 = f(xs, us)
        heun = ca.Function("heun", [xs, us], [xs + dt / 2 * (k1 + f(xs + dt * k1, us))])

        U = ca.SX.sym("U", N)
        x0 = ca.SX.sym("x0", 3)
        xdes = ca.SX.sym("xdes", 3, N + 1)  # column k = xdes[k]
        udes = ca.SX.sym("udes", N + 1)
        Q, R, P = ca.DM(self.Q), self.R, ca.DM(self.P)

        def stage(x: Any, u: Any, k: int) -> Any:
            e = x - xdes[:, k]
            return ca.bilin(Q, e, e) + R * (u - udes[k]) ** 2

        # J and the states as functions of the inputs (single shooting): the exact definition, used for the
        # reported cost and trajectory whatever the formulation.
        X = [x0]
        J: Any = 0  # a CasADi expression from the first stage on
        for k in range(N):
            X.append(heun(X[k], U[k]))
            J = J + dt / 2 * (stage(X[k], U[k], k) + stage(X[k + 1], U[k], k + 1))
        eN = X[N] - xdes[:, N]
        J = J + ca.bilin(P, eN, eN)
        Xmat = ca.horzcat(*X).T  # (N+1, 3)

        p_nlp = ca.vertcat(x0, ca.vec(xdes), udes)
        self._cost_fn = ca.Function("J", [U, p_nlp], [J])
        self._traj_fn = ca.Function("X", [U, x0], [Xmat])

        if self.formulation == "single":
            self._nlp = {"x": U, "p": p_nlp, "f": J}
            self._lbw = np.full(N, self.u_min)
            self._ubw = np.full(N, self.u_max)
            self._u_idx = np.arange(N)
        else:
            # Variables w = [u_0, x_1, u_1, x_2, ..., u_{N-1}, x_N]; constraints heun(x_k, u_k) - x_{k+1} = 0.
            Xv = ca.SX.sym("X", 3, N)  # column k = x_{k+1}
            Jm: Any = 0
            g = []
            xp = x0
            for k in range(N):
                xn = Xv[:, k]
                g.append(heun(xp, U[k]) - xn)
                Jm = Jm + dt / 2 * (stage(xp, U[k], k) + stage(xn, U[k], k + 1))
                xp = xn
            eN = xp - xdes[:, N]
            Jm = Jm + ca.bilin(P, eN, eN)
            w = ca.vertcat(*[ca.vertcat(U[k], Xv[:, k]) for k in range(N)])
            self._nlp = {"x": w, "p": p_nlp, "f": Jm, "g": ca.vertcat(*g)}
            self._lbw = np.tile([self.u_min, -np.inf, -np.inf, -np.inf], N)
            self._ubw = np.tile([self.u_max, np.inf, np.inf, np.inf], N)
            self._u_idx = 4 * np.arange(N)
        self._cold_solver = ca.nlpsol("ipopt_ocp_cold", "ipopt", self._nlp, dict(self._base_opts))

    def _initial_w(self, u0: np.ndarray, x0: np.ndarray) -> np.ndarray:
        if self.formulation == "single":
            return u0
        X = np.asarray(self._traj_fn(u0, x0), dtype=float)  # feasible initial states: simulate u0
        return np.column_stack([u0, X[1:]]).reshape(-1)

    def _warm(self) -> Any:
        if self._warm_solver is None:
            opts = dict(self._base_opts)
            warm = {
                "ipopt.warm_start_init_point": "yes",
                "ipopt.warm_start_bound_push": 1e-9,
                "ipopt.warm_start_bound_frac": 1e-9,
                "ipopt.warm_start_slack_bound_push": 1e-9,
                "ipopt.warm_start_slack_bound_frac": 1e-9,
                "ipopt.warm_start_mult_bound_push": 1e-9,
                "ipopt.mu_init": 1e-6,
            }
            for k, v in warm.items():
                opts.setdefault(k, v)
            self._warm_solver = ca.nlpsol("ipopt_ocp_warm", "ipopt", self._nlp, opts)
        return self._warm_solver

    # ------------------------------------------------------------------------------------------ inputs
    def _params(self, x0: Any, xdes: Any, udes: Any) -> np.ndarray:
        N = self.N
        x0 = _as_matrix("x0", x0, (3,))
        xdes = _as_matrix("xdes", xdes, (N + 1, 3))
        udes = _as_matrix("udes", udes, (N + 1,))
        # xdes row-major = the (3, N+1) matrix of columns xdes[k], column-major (CasADi's vec).
        return np.concatenate([x0, xdes.reshape(-1), udes])

    def _inputs(self, u: Any, name: str) -> np.ndarray:
        return _as_matrix(name, u, (self.N,))

    @property
    def last_lam_x(self) -> np.ndarray | None:
        """Input-bound multipliers (N,) of the last solve (reused by the next warm-started solve), or None."""
        return None if self._last_lam_x is None else self._last_lam_x[self._u_idx].copy()

    def reset_warm_start(self) -> None:
        """Forget the stored multipliers: the next solve is a cold one."""
        self._last_lam_x = None
        self._last_lam_g = None

    # ------------------------------------------------------------------------------------------ public
    def solve(
        self,
        x0: Any,
        xdes: Any,
        udes: Any,
        u_init: Any = None,
        *,
        warm_multipliers: bool = True,
        lam_x_init: Any = None,
    ) -> NLPSolution:
        """Solve the OCP from ``x0`` for the references ``xdes``, ``udes``.

        Parameters
        ----------
        x0 : array_like, shape (3,)
            Initial state ``[theta, omega, a]`` [rad, rad/s, -].
        xdes : array_like, shape (N+1, 3)
            State reference at the stages ``t_0..t_N`` [rad, rad/s, -].
        udes : array_like, shape (N+1,)
            Input reference at the stages ``t_0..t_N`` [-] (entry N is unused by J, kept for symmetry).
        u_init : array_like, shape (N,), optional
            Initial guess of the inputs (e.g. the shifted previous solution) [-]; clipped into the bounds.
            Default: the middle of the bounds, ``(u_min + u_max) / 2``, at every stage (a cold start).
        warm_multipliers : bool
            With ``u_init`` given: also reuse bound multipliers (``lam_x_init`` or, if that is None, those of
            the previous solve, as stored) and IPOPT's warm-start initialisation. Ignored without ``u_init``
            or without multipliers to reuse. The multipliers are used as given: shifting them along with
            ``u_init`` is the caller's business (pass ``lam_x_init``).
        lam_x_init : array_like, shape (N,), optional
            Input-bound multipliers to warm start from (CasADi sign convention, see :class:`NLPSolution`).
            With ``"multiple"`` shooting the multipliers of the Heun constraints still come from the previous
            solve (zero if none).

        Returns
        -------
        NLPSolution
        """
        p = self._params(x0, xdes, udes)
        if u_init is None:
            u0 = np.full(self.N, 0.5 * (self.u_min + self.u_max))
        else:
            u0 = np.clip(self._inputs(u_init, "u_init"), self.u_min, self.u_max)
        args: dict[str, Any] = {"x0": self._initial_w(u0, p[:3]), "p": p, "lbx": self._lbw, "ubx": self._ubw}
        if self.formulation == "multiple":
            args["lbg"] = 0.0
            args["ubg"] = 0.0
        warm = False
        if u_init is not None and warm_multipliers:
            if lam_x_init is not None:
                lam_x0 = np.zeros(self._lbw.size)
                lam_x0[self._u_idx] = self._inputs(lam_x_init, "lam_x_init")
                warm = True
            elif self._last_lam_x is not None:
                lam_x0 = self._last_lam_x
                warm = True
            if warm:
                args["lam_x0"] = lam_x0
                if self.formulation == "multiple" and self._last_lam_g is not None:
                    args["lam_g0"] = self._last_lam_g
        solver = self._warm() if warm else self._cold_solver
        t0 = time.perf_counter()
        sol = solver(**args)
        elapsed = time.perf_counter() - t0
        stats = solver.stats()
        w = np.asarray(sol["x"], dtype=float).reshape(-1)
        lam_w = np.asarray(sol["lam_x"], dtype=float).reshape(-1)
        lam_g = np.asarray(sol["lam_g"], dtype=float).reshape(-1)
        if np.all(np.isfinite(lam_w)) and np.all(np.isfinite(lam_g)):
            self._last_lam_x = lam_w.copy()
            self._last_lam_g = lam_g.copy()
        # IPOPT honours the original bounds on exit; clip anyway so that u is feasible to the last bit.
        u = np.clip(w[self._u_idx], self.u_min, self.u_max)
        return NLPSolution(
            u=u,
            J=float(self._cost_fn(u, p)),
            x=np.asarray(self._traj_fn(u, p[:3]), dtype=float),
            iterations=int(stats.get("iter_count", -1)),
            success=bool(stats.get("success", False)),
            status=str(stats.get("return_status", "unknown")),
            solve_time_s=elapsed,
            lam_x=lam_w[self._u_idx].copy(),
            warm_started=warm,
        )

    def cost(self, x0: Any, xdes: Any, udes: Any, u: Any) -> float:
        """The cost J of the input sequence ``u`` (CasADi evaluation of the NLP objective).

        Parameters
        ----------
        x0 : array_like, shape (3,)
            Initial state [rad, rad/s, -].
        xdes : array_like, shape (N+1, 3)
            State reference at the stages [rad, rad/s, -].
        udes : array_like, shape (N+1,)
            Input reference at the stages [-].
        u : array_like, shape (N,)
            Inputs ``u_0..u_{N-1}`` [-] (not required to satisfy the bounds).

        Returns
        -------
        float
            J [-].
        """
        p = self._params(x0, xdes, udes)
        return float(self._cost_fn(self._inputs(u, "u"), p))

    def simulate(self, x0: Any, u: Any) -> np.ndarray:
        """States ``x_0..x_N`` (shape (N+1, 3)) of the Heun recursion under ``u`` (shape (N,)) from ``x0``."""
        x0 = _as_matrix("x0", x0, (3,))
        return np.asarray(self._traj_fn(self._inputs(u, "u"), x0), dtype=float)
