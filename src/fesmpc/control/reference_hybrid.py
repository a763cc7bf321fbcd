"""An independent reference solver of the hybrid OCP (:class:`~fesmpc.control.hybrid_ocp.HybridOCP`): CasADi +
IPOPT, the optimality oracle of the hybrid solver's tests.

The same discrete problem (Heun recursion, trapezoidal stage cost, terminal weight, the predicted loss of
fitness) by single shooting with the exact Hessian; the right-hand side is the SymPy definition of
:func:`fesmpc.model.symbolic.knee_dynamics` (``fatigue_state=True, motor=True``) turned into CasADi, so nothing
of the compiled kernels is shared. CasADi is optional (``pip install 'fesmpc[bench]'``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import sympy as sp

from ..model.symbolic import knee_dynamics
from .hybrid_ocp import HybridOCP
from .reference_nlp import NLPSolution, _require_casadi

__all__ = ["IpoptHybridOCP"]

_FUNCS = ("exp", "tanh", "cos", "sin", "sqrt", "log", "tan", "atan", "cosh", "sinh")


class IpoptHybridOCP:
    """The hybrid OCP solved by IPOPT (single shooting, exact Hessian, bounds not relaxed).

    Parameters
    ----------
    ocp : HybridOCP
        The problem (model, motor, weights, bounds, horizon).
    tol : float
        IPOPT's convergence tolerance.
    max_iter : int
        IPOPT's iteration limit.
    """

    def __init__(self, ocp: HybridOCP, *, tol: float = 1e-10, max_iter: int = 500) -> None:
        _require_casadi()
        import casadi as ca

        self.ocp = ocp
        sm = knee_dynamics(ocp.model.muscle, fatigue_state=True, motor=True)
        p = np.asarray(ocp.p, dtype=float)
        modules = [{name: getattr(ca, name) for name in _FUNCS} | {"Abs": ca.fabs}, "math"]
        fn = sp.lambdify((*sm.states, *sm.inputs, *sm.params), list(sm.f), modules=modules)
        x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
        f = ca.Function("f", [x, u], [ca.vertcat(*[ca.SX(e) for e in fn(*ca.vertsplit(x), *ca.vertsplit(u), *p)])])
        N, dt, nu = ocp.N, ocp.dt, ocp.nu
        scale = ocp.scale
        W = ocp.weights
        Q, P = ca.DM(np.asarray(ocp.cost.Q)), ca.DM(np.asarray(ocp.cost.P))
        Un = ca.SX.sym("U", nu, N)  # normalised inputs, column k = stage k
        x0 = ca.SX.sym("x0", 4)
        xdes = ca.SX.sym("xdes", 3, N + 1)
        udes = ca.SX.sym("udes", nu, N + 1)  # normalised

        def stage(xk: Any, uk: Any, k: int) -> Any:
            e = xk[:3] - xdes[:, k]
            du = uk - udes[:, k]
            return ca.bilin(Q, e, e) + sum(W[j] * du[j] ** 2 for j in range(nu))

        X: list[Any] = [x0]
        J: Any = 0
        for k in range(N):
            uk = Un[:, k] * ca.DM(scale)
            k1 = f(X[k], uk)
            X.append(X[k] + dt / 2 * (k1 + f(X[k] + dt * k1, uk)))
            J = J + dt / 2 * (stage(X[k], Un[:, k], k) + stage(X[k + 1], Un[:, k], k + 1))
        eN = X[N][:3] - xdes[:, N]
        J = J + ca.bilin(P, eN, eN) + ocp.fatigue_weight * (x0[3] - X[N][3])
        params = ca.vertcat(x0, ca.vec(xdes), ca.vec(udes))
        self._traj = ca.Function("X", [ca.vec(Un), x0], [ca.horzcat(*X).T])
        opts: dict[str, Any] = {
            "ipopt.print_level": 0,
            "print_time": False,
            "ipopt.sb": "yes",
            "ipopt.tol": float(tol),
            "ipopt.max_iter": int(max_iter),
            "ipopt.bound_relax_factor": 0.0,
        }
        self._solver = ca.nlpsol("ipopt_hybrid", "ipopt", {"x": ca.vec(Un), "p": params, "f": J}, opts)
        lo, hi = ocp.actuators.lower / scale, ocp.actuators.upper / scale
        self._lbx, self._ubx = np.tile(lo, N), np.tile(hi, N)

    def solve(
        self, x0: np.ndarray, xdes: np.ndarray, udes: np.ndarray, U_init: np.ndarray | None = None
    ) -> NLPSolution:
        """Solve from ``x0`` (4,) with ``xdes`` (N+1, 3) and ``udes`` (N+1, nu) (physical units).

        Parameters
        ----------
        x0 : ndarray, shape (4,)
            Initial state ``[theta, omega, a, mu]``.
        xdes : ndarray, shape (N+1, 3)
            State reference per stage.
        udes : ndarray, shape (N+1, nu)
            Input reference per stage (stimulation [-], motor torque [N m]).
        U_init : ndarray, shape (N, nu), optional
            Initial guess (default ``udes[:-1]``).

        Returns
        -------
        NLPSolution
            ``u`` (N, nu) in physical units, ``x`` (N+1, 4) its Heun trajectory, ``J``, IPOPT's status.
        """
        import time

        xdes, udes = self.ocp.check_references(xdes, udes)
        scale = self.ocp.scale
        U0 = udes[:-1] if U_init is None else np.asarray(U_init, dtype=float)
        params = np.concatenate(
            [np.asarray(x0, float), xdes.T.reshape(-1, order="F"), (udes / scale).T.reshape(-1, order="F")]
        )
        t0 = time.perf_counter()
        r = self._solver(x0=(U0 / scale).reshape(-1), p=params, lbx=self._lbx, ubx=self._ubx)
        elapsed = time.perf_counter() - t0
        stats = self._solver.stats()
        U = np.asarray(r["x"], dtype=float).reshape(self.ocp.N, self.ocp.nu) * scale
        return NLPSolution(
            u=U,
            x=np.asarray(self._traj(r["x"], np.asarray(x0, float)), dtype=float),
            J=float(r["f"]),
            success=bool(stats["success"]),
            status=str(stats["return_status"]),
            iterations=int(stats["iter_count"]),
            solve_time_s=elapsed,
        )
