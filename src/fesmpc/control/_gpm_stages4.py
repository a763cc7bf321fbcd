"""The stages of the discrete OCP for the 4-state model ``[theta, omega, a, mu]`` (the fitness ``mu`` with its
Riener-type dynamics), with a weight on the predicted loss of fitness: simulation, cost and its exact gradient
(the adjoint of the Heun map). numba kernels, bound to a muscle model through its generated ``f4`` / ``fjac4``
(the derivatives of the fitness dynamics come from the symbolic model, as the 3-state ones do).

Same names and arguments as :mod:`fesmpc.control._gpm_stages3`, so the iterations of
:mod:`fesmpc.control._gpm_kernels` run on either. The tracking cost weighs the first three states as there
(``xdes`` has 3 columns, ``Q`` and ``P`` are 3x3); the fitness is not tracked but its loss over the horizon
costs ``wf`` per unit:

    J = sum_k dt/2 (l(x_k, u_k, k) + l(x_{k+1}, u_k, k+1)) + e_N' P e_N + wf (mu_0 - mu_N)

with ``e = x[:3] - xd`` and ``l`` the stage cost of the 3-state problem.
"""

import numba
import numpy as np

from fesmpc.control._gpm_stages3 import _clip, _quad  # model-free: the tracking cost and the bound are the same
from fesmpc.model._kernels_hill import f4 as f, fjac4 as fjac

#: States of the model.
NX = 4
#: Columns of the Jacobian storage per stage: A row-major (NX * NX), then B (NX).
NJ = NX * NX + NX


@numba.njit(cache=True, inline="always")
def _heun(
    th: float, om: float, a: float, mu: float, u: float, p: np.ndarray, dt: float, h2: float
) -> tuple[float, float, float, float]:
    """One Heun step of the model (input held): the next state."""
    r1 = f(th, om, a, mu, u, p)
    r2 = f(th + dt * r1[0], om + dt * r1[1], a + dt * r1[2], mu + dt * r1[3], u, p)
    return (th + h2 * (r1[0] + r2[0]), om + h2 * (r1[1] + r2[1]), a + h2 * (r1[2] + r2[2]), mu + h2 * (r1[3] + r2[3]))


@numba.njit(cache=True)
def forward_cost(
    x0: np.ndarray,
    u: np.ndarray,
    xdes: np.ndarray,
    udes: np.ndarray,
    p: np.ndarray,
    Q: np.ndarray,
    P: np.ndarray,
    R: float,
    wf: float,
    dt: float,
    X: np.ndarray,
) -> float:
    """Simulate the Heun map from ``x0`` (4,) under ``u`` into ``X`` (N+1, 4) and return J."""
    N = u.shape[0]
    th, om, a, mu = x0[0], x0[1], x0[2], x0[3]
    X[0, 0], X[0, 1], X[0, 2], X[0, 3] = th, om, a, mu
    h2 = 0.5 * dt
    lprev = _quad(th - xdes[0, 0], om - xdes[0, 1], a - xdes[0, 2], Q)
    J = 0.0
    for k in range(N):
        uk = u[k]
        th, om, a, mu = _heun(th, om, a, mu, uk, p, dt, h2)
        X[k + 1, 0], X[k + 1, 1], X[k + 1, 2], X[k + 1, 3] = th, om, a, mu
        lnext = _quad(th - xdes[k + 1, 0], om - xdes[k + 1, 1], a - xdes[k + 1, 2], Q)
        e0 = uk - udes[k]
        e1 = uk - udes[k + 1]
        J += h2 * (lprev + lnext + R * (e0 * e0 + e1 * e1))
        lprev = lnext
    return J + _quad(th - xdes[N, 0], om - xdes[N, 1], a - xdes[N, 2], P) + wf * (x0[3] - mu)


@numba.njit(cache=True)
def _trial_cost(
    x0: np.ndarray,
    u: np.ndarray,
    d: np.ndarray,
    alpha: float,
    umin: float,
    umax: float,
    xdes: np.ndarray,
    udes: np.ndarray,
    p: np.ndarray,
    Q: np.ndarray,
    P: np.ndarray,
    R: float,
    wf: float,
    dt: float,
) -> float:
    """J at the trial input ``clip(u - alpha d)`` (no states stored)."""
    N = u.shape[0]
    h2 = 0.5 * dt
    th, om, a, mu = x0[0], x0[1], x0[2], x0[3]
    lprev = _quad(th - xdes[0, 0], om - xdes[0, 1], a - xdes[0, 2], Q)
    J = 0.0
    for k in range(N):
        v = _clip(u[k] - alpha * d[k], umin, umax)
        th, om, a, mu = _heun(th, om, a, mu, v, p, dt, h2)
        lnext = _quad(th - xdes[k + 1, 0], om - xdes[k + 1, 1], a - xdes[k + 1, 2], Q)
        J += h2 * (lprev + lnext + R * ((v - udes[k]) ** 2 + (v - udes[k + 1]) ** 2))
        lprev = lnext
    return J + _quad(th - xdes[N, 0], om - xdes[N, 1], a - xdes[N, 2], P) + wf * (x0[3] - mu)


@numba.njit(cache=True)
def forward_cost3(
    x0: np.ndarray,
    u: np.ndarray,
    d: np.ndarray,
    a0: float,
    a1: float,
    a2: float,
    umin: float,
    umax: float,
    xdes: np.ndarray,
    udes: np.ndarray,
    p: np.ndarray,
    Q: np.ndarray,
    P: np.ndarray,
    R: float,
    wf: float,
    dt: float,
) -> tuple[float, float, float]:
    """J at the three trial inputs ``clip(u - a_i d)``."""
    return (
        _trial_cost(x0, u, d, a0, umin, umax, xdes, udes, p, Q, P, R, wf, dt),
        _trial_cost(x0, u, d, a1, umin, umax, xdes, udes, p, Q, P, R, wf, dt),
        _trial_cost(x0, u, d, a2, umin, umax, xdes, udes, p, Q, P, R, wf, dt),
    )


@numba.njit(cache=True)
def forward_jac(
    x0: np.ndarray,
    u: np.ndarray,
    xdes: np.ndarray,
    udes: np.ndarray,
    p: np.ndarray,
    Q: np.ndarray,
    P: np.ndarray,
    R: float,
    wf: float,
    dt: float,
    X: np.ndarray,
    J1: np.ndarray,
    J2: np.ndarray,
) -> float:
    """As :func:`forward_cost`, also storing the Jacobians at both Heun stages in ``J1``, ``J2`` (N, 20)."""
    N = u.shape[0]
    th, om, a, mu = x0[0], x0[1], x0[2], x0[3]
    X[0, 0], X[0, 1], X[0, 2], X[0, 3] = th, om, a, mu
    h2 = 0.5 * dt
    lprev = _quad(th - xdes[0, 0], om - xdes[0, 1], a - xdes[0, 2], Q)
    J = 0.0
    for k in range(N):
        uk = u[k]
        r1 = fjac(th, om, a, mu, uk, p)
        r2 = fjac(th + dt * r1[0], om + dt * r1[1], a + dt * r1[2], mu + dt * r1[3], uk, p)
        for i in range(NJ):
            J1[k, i] = r1[NX + i]
            J2[k, i] = r2[NX + i]
        th, om = th + h2 * (r1[0] + r2[0]), om + h2 * (r1[1] + r2[1])
        a, mu = a + h2 * (r1[2] + r2[2]), mu + h2 * (r1[3] + r2[3])
        X[k + 1, 0], X[k + 1, 1], X[k + 1, 2], X[k + 1, 3] = th, om, a, mu
        lnext = _quad(th - xdes[k + 1, 0], om - xdes[k + 1, 1], a - xdes[k + 1, 2], Q)
        e0 = uk - udes[k]
        e1 = uk - udes[k + 1]
        J += h2 * (lprev + lnext + R * (e0 * e0 + e1 * e1))
        lprev = lnext
    return J + _quad(th - xdes[N, 0], om - xdes[N, 1], a - xdes[N, 2], P) + wf * (x0[3] - mu)


@numba.njit(cache=True, inline="always")
def _at(Jk: np.ndarray, k: int, m0: float, m1: float, m2: float, m3: float) -> tuple[float, float, float, float]:
    """``A' m`` for the Jacobian row ``Jk[k]`` (A row-major: ``A[i, j] = Jk[k, 4 i + j]``)."""
    return (
        Jk[k, 0] * m0 + Jk[k, 4] * m1 + Jk[k, 8] * m2 + Jk[k, 12] * m3,
        Jk[k, 1] * m0 + Jk[k, 5] * m1 + Jk[k, 9] * m2 + Jk[k, 13] * m3,
        Jk[k, 2] * m0 + Jk[k, 6] * m1 + Jk[k, 10] * m2 + Jk[k, 14] * m3,
        Jk[k, 3] * m0 + Jk[k, 7] * m1 + Jk[k, 11] * m2 + Jk[k, 15] * m3,
    )


@numba.njit(cache=True, inline="always")
def _qe(W: np.ndarray, e0: float, e1: float, e2: float) -> tuple[float, float, float]:
    """``W e`` for the 3x3 weight ``W``."""
    return (
        W[0, 0] * e0 + W[0, 1] * e1 + W[0, 2] * e2,
        W[1, 0] * e0 + W[1, 1] * e1 + W[1, 2] * e2,
        W[2, 0] * e0 + W[2, 1] * e1 + W[2, 2] * e2,
    )


@numba.njit(cache=True)
def backward_gradient(
    u: np.ndarray,
    xdes: np.ndarray,
    udes: np.ndarray,
    Q: np.ndarray,
    P: np.ndarray,
    R: float,
    wf: float,
    dt: float,
    X: np.ndarray,
    J1: np.ndarray,
    J2: np.ndarray,
    g: np.ndarray,
) -> None:
    """Adjoint recursion of the Heun map: writes dJ/du_k into ``g`` (uses the Jacobians of forward_jac)."""
    N = u.shape[0]
    h2 = 0.5 * dt
    # mu = dJ/dx_N = [2 P e_N + dt Q e_N, -wf]
    e0, e1, e2 = X[N, 0] - xdes[N, 0], X[N, 1] - xdes[N, 1], X[N, 2] - xdes[N, 2]
    p0, p1, p2 = _qe(P, e0, e1, e2)
    q0, q1, q2 = _qe(Q, e0, e1, e2)
    m0, m1, m2, m3 = 2.0 * p0 + dt * q0, 2.0 * p1 + dt * q1, 2.0 * p2 + dt * q2, -wf
    for k in range(N - 1, -1, -1):
        # v = A2' mu ; w = mu + dt v
        v0, v1, v2, v3 = _at(J2, k, m0, m1, m2, m3)
        w0, w1, w2, w3 = m0 + dt * v0, m1 + dt * v1, m2 + dt * v2, m3 + dt * v3
        uk = u[k]
        g[k] = dt * R * ((uk - udes[k]) + (uk - udes[k + 1])) + h2 * (
            J1[k, 16] * w0
            + J1[k, 17] * w1
            + J1[k, 18] * w2
            + J1[k, 19] * w3
            + J2[k, 16] * m0
            + J2[k, 17] * m1
            + J2[k, 18] * m2
            + J2[k, 19] * m3
        )
        if k > 0:
            # mu <- Phi_x' mu + 2 dt Q e_k = mu + dt/2 (v + A1' w) + 2 dt Q e_k
            e0, e1, e2 = X[k, 0] - xdes[k, 0], X[k, 1] - xdes[k, 1], X[k, 2] - xdes[k, 2]
            q0, q1, q2 = _qe(Q, e0, e1, e2)
            s0, s1, s2, s3 = _at(J1, k, w0, w1, w2, w3)
            m0 = m0 + h2 * (v0 + s0) + 2.0 * dt * q0
            m1 = m1 + h2 * (v1 + s1) + 2.0 * dt * q1
            m2 = m2 + h2 * (v2 + s2) + 2.0 * dt * q2
            m3 = m3 + h2 * (v3 + s3)


@numba.njit(cache=True)
def simulate(x0: np.ndarray, u: np.ndarray, p: np.ndarray, dt: float, X: np.ndarray) -> None:
    """Heun simulation of the 4-state model (input held) into ``X`` (N+1, 4)."""
    N = u.shape[0]
    th, om, a, mu = x0[0], x0[1], x0[2], x0[3]
    X[0, 0], X[0, 1], X[0, 2], X[0, 3] = th, om, a, mu
    h2 = 0.5 * dt
    for k in range(N):
        th, om, a, mu = _heun(th, om, a, mu, u[k], p, dt, h2)
        X[k + 1, 0], X[k + 1, 1], X[k + 1, 2], X[k + 1, 3] = th, om, a, mu
