"""numba kernels of the hybrid OCP's stages (the ``control/_hgpm_*`` family): simulation, cost and its exact
gradient (the adjoint of the Heun map) for a model with any number of inputs.

The controller's model is the hybrid knee with the fitness as a state, ``x = [theta, omega, a, mu]``
(:func:`fesmpc.model.symbolic.knee_dynamics` with ``fatigue_state=True, motor=True``: its right-hand side and
Jacobians generated from the symbolic model). The inputs are a matrix ``U`` (N, NU), one row per stage, each
column an actuator in the normalised units of the optimisation (``scale[j]`` times it is the model's input:
1 for the stimulation, the torque bound for the motor, so that one gradient step moves every input by a
comparable fraction of its range). :func:`model_rhs` and :func:`model_jac` are the only functions that know
how many inputs the model has; everything else loops over ``U.shape[1]``. The cost (``docs/hybrid.md``)::

    J = sum_k dt/2 (l(x_k, u_k, k) + l(x_{k+1}, u_k, k+1)) + e_N' P e_N + wf (mu_0 - mu_N)
    l(x, u, k) = e' Q e + sum_j R_j (u_j - udes_kj)^2,   e = x[:3] - xdes_k

The Jacobians of the Heun map per stage (``GA`` (N, NX, NX), ``GB`` (N, NX, NU)) are stored by
:func:`forward_jac` for the gradient, the Cauchy step and the Newton rule's Riccati sweep.
"""

import numba
import numpy as np

from fesmpc.model._kernels_hill_hybrid import rhs4m, rhs_jac4m

__all__ = ["NX", "NU", "model_rhs", "model_jac", "forward_cost", "forward_jac", "backward_gradient", "simulate"]

#: States of the controller's model.
NX = 4
#: Inputs of the controller's model: the normalised stimulation, the motor's torque over its scale.
NU = 2


@numba.njit(cache=True, inline="always")
def model_rhs(x: np.ndarray, U: np.ndarray, k: int, scale: np.ndarray, p: np.ndarray, out: np.ndarray) -> None:
    """``out = f(x, scale * U[k])``."""
    rhs4m(x, U[k, 0] * scale[0], U[k, 1] * scale[1], p, out)


@numba.njit(cache=True, inline="always")
def model_jac(
    x: np.ndarray,
    U: np.ndarray,
    k: int,
    scale: np.ndarray,
    p: np.ndarray,
    out: np.ndarray,
    A: np.ndarray,
    B: np.ndarray,
) -> None:
    """``out = f``, ``A = df/dx``, ``B = df/dU`` (per unit of the normalised inputs) at ``x, scale * U[k]``."""
    rhs_jac4m(x, U[k, 0] * scale[0], U[k, 1] * scale[1], p, out, A, B)
    for i in range(NX):
        for j in range(NU):
            B[i, j] *= scale[j]


@numba.njit(cache=True, inline="always")
def _quad(X: np.ndarray, k: int, xdes: np.ndarray, W: np.ndarray) -> float:
    """``e' W e`` with ``e = X[k, :3] - xdes[k]``."""
    s = 0.0
    for i in range(3):
        ei = X[k, i] - xdes[k, i]
        for j in range(3):
            s += ei * W[i, j] * (X[k, j] - xdes[k, j])
    return s


@numba.njit(cache=True, inline="always")
def _input_cost(U: np.ndarray, k: int, udes: np.ndarray, R: np.ndarray) -> float:
    """``sum_j R_j ((u_kj - udes_kj)^2 + (u_kj - udes_k+1,j)^2)``."""
    s = 0.0
    for j in range(U.shape[1]):
        e0 = U[k, j] - udes[k, j]
        e1 = U[k, j] - udes[k + 1, j]
        s += R[j] * (e0 * e0 + e1 * e1)
    return s


@numba.njit(cache=True)
def simulate(
    x0: np.ndarray, U: np.ndarray, p: np.ndarray, dt: float, scale: np.ndarray, X: np.ndarray, SX: np.ndarray
) -> None:
    """The Heun map from ``x0`` under ``U`` into ``X`` (N+1, NX); ``SX``: scratch (>= 3, NX)."""
    h2 = 0.5 * dt
    r1, r2, xm = SX[0], SX[1], SX[2]
    for i in range(NX):
        X[0, i] = x0[i]
    for k in range(U.shape[0]):
        for i in range(NX):
            xm[i] = X[k, i]
        model_rhs(xm, U, k, scale, p, r1)
        for i in range(NX):
            xm[i] = X[k, i] + dt * r1[i]
        model_rhs(xm, U, k, scale, p, r2)
        for i in range(NX):
            X[k + 1, i] = X[k, i] + h2 * (r1[i] + r2[i])


@numba.njit(cache=True)
def _cost(
    x0: np.ndarray,
    U: np.ndarray,
    xdes: np.ndarray,
    udes: np.ndarray,
    Q: np.ndarray,
    P: np.ndarray,
    R: np.ndarray,
    wf: float,
    dt: float,
    X: np.ndarray,
) -> float:
    """J of the trajectory ``X`` under ``U``."""
    N = U.shape[0]
    h2 = 0.5 * dt
    lprev = _quad(X, 0, xdes, Q)
    J = 0.0
    for k in range(N):
        lnext = _quad(X, k + 1, xdes, Q)
        J += h2 * (lprev + lnext + _input_cost(U, k, udes, R))
        lprev = lnext
    return J + _quad(X, N, xdes, P) + wf * (x0[3] - X[N, 3])


@numba.njit(cache=True)
def forward_cost(
    x0: np.ndarray,
    U: np.ndarray,
    xdes: np.ndarray,
    udes: np.ndarray,
    p: np.ndarray,
    Q: np.ndarray,
    P: np.ndarray,
    R: np.ndarray,
    wf: float,
    dt: float,
    scale: np.ndarray,
    X: np.ndarray,
    SX: np.ndarray,
) -> float:
    """Simulate ``U`` from ``x0`` into ``X`` and return J."""
    simulate(x0, U, p, dt, scale, X, SX)
    return _cost(x0, U, xdes, udes, Q, P, R, wf, dt, X)


@numba.njit(cache=True)
def forward_jac(
    x0: np.ndarray,
    U: np.ndarray,
    xdes: np.ndarray,
    udes: np.ndarray,
    p: np.ndarray,
    Q: np.ndarray,
    P: np.ndarray,
    R: np.ndarray,
    wf: float,
    dt: float,
    scale: np.ndarray,
    X: np.ndarray,
    SX: np.ndarray,
    SA: np.ndarray,
    SB: np.ndarray,
    GA: np.ndarray,
    GB: np.ndarray,
) -> float:
    """Simulate as :func:`forward_cost` and store the Heun map's Jacobians per stage,
    ``GA_k = I + dt/2 (A1 + A2 + dt A2 A1)``, ``GB_k = dt/2 (B1 + B2 + dt A2 B1)`` (the model's Jacobians at
    the two evaluation points); return J. ``SA`` (2, NX, NX), ``SB`` (2, NX, NU): scratch."""
    h2 = 0.5 * dt
    nu = U.shape[1]
    r1, r2, xm = SX[0], SX[1], SX[2]
    A1, A2, B1, B2 = SA[0], SA[1], SB[0], SB[1]
    for i in range(NX):
        X[0, i] = x0[i]
    for k in range(U.shape[0]):
        for i in range(NX):
            xm[i] = X[k, i]
        model_jac(xm, U, k, scale, p, r1, A1, B1)
        for i in range(NX):
            xm[i] = X[k, i] + dt * r1[i]
        model_jac(xm, U, k, scale, p, r2, A2, B2)
        for i in range(NX):
            X[k + 1, i] = X[k, i] + h2 * (r1[i] + r2[i])
            for j in range(NX):
                s = 0.0
                for m in range(NX):
                    s += A2[i, m] * A1[m, j]
                v = h2 * (A1[i, j] + A2[i, j] + dt * s)
                GA[k, i, j] = v + 1.0 if i == j else v
            for j in range(nu):
                s = 0.0
                for m in range(NX):
                    s += A2[i, m] * B1[m, j]
                GB[k, i, j] = h2 * (B1[i, j] + B2[i, j] + dt * s)
    return _cost(x0, U, xdes, udes, Q, P, R, wf, dt, X)


@numba.njit(cache=True)
def backward_gradient(
    U: np.ndarray,
    xdes: np.ndarray,
    udes: np.ndarray,
    Q: np.ndarray,
    P: np.ndarray,
    R: np.ndarray,
    wf: float,
    dt: float,
    X: np.ndarray,
    GA: np.ndarray,
    GB: np.ndarray,
    SX: np.ndarray,
    G: np.ndarray,
) -> None:
    """The exact gradient ``G = dJ/dU`` (N, NU) by the adjoint of the Heun map, from the trajectory and the
    Jacobians :func:`forward_jac` stored; ``SX``: scratch (>= 2, NX)."""
    N = U.shape[0]
    nu = U.shape[1]
    h2 = 0.5 * dt
    lam, nxt = SX[0], SX[1]
    for i in range(NX):
        lam[i] = 0.0
    for i in range(3):
        s = 0.0
        for j in range(3):
            s += (h2 * Q[i, j] + P[i, j]) * (X[N, j] - xdes[N, j])
        lam[i] = 2.0 * s
    lam[3] = -wf
    for k in range(N - 1, -1, -1):
        for j in range(nu):
            s = 2.0 * h2 * R[j] * (2.0 * U[k, j] - udes[k, j] - udes[k + 1, j])
            for i in range(NX):
                s += GB[k, i, j] * lam[i]
            G[k, j] = s
        if k == 0:
            break
        for i in range(NX):
            s = 0.0
            for m in range(NX):
                s += GA[k, m, i] * lam[m]
            nxt[i] = s
        for i in range(3):
            e = 0.0
            for j in range(3):
                e += Q[i, j] * (X[k, j] - xdes[k, j])
            nxt[i] += 2.0 * dt * e
        for i in range(NX):
            lam[i] = nxt[i]
