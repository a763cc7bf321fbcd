"""The stages of the discrete OCP for the 3-state model ``[theta, omega, a]``: simulation, cost and its exact
gradient (the adjoint of the Heun map), unrolled on scalars. numba kernels, bound to a muscle model through
its ``f3`` / ``fjac3``.

The iterations (:mod:`fesmpc.control._gpm_kernels`) call these functions by name; the 4-state problem with
the fitness (:mod:`fesmpc.control._gpm_stages4`) defines the same names with the same arguments, so one
iteration kernel serves both (:func:`fesmpc.control.gpm.solver_kernels` binds it to either). ``wf``, the
weight on the predicted loss of fitness, is unused here.

Discrete problem (stage k = 0..N-1, input held over a stage, Heun step, trapezoidal stage cost):
    x_{k+1} = x_k + dt/2 (f(x_k, u_k) + f(x_k + dt f(x_k, u_k), u_k))
    J = sum_k dt/2 (l(x_k, u_k, k) + l(x_{k+1}, u_k, k+1)) + (x_N - xd_N)' P (x_N - xd_N)
    l(x, u, k) = (x - xd_k)' Q (x - xd_k) + R (u - ud_k)^2
"""

import numba
import numpy as np

from fesmpc.model._kernels_hill import f3 as f, fjac3 as fjac

#: States of the model.
NX = 3
#: Columns of the Jacobian storage per stage: A row-major (NX * NX), then B (NX).
NJ = NX * NX + NX


@numba.njit(cache=True)
def _quad(e0: float, e1: float, e2: float, W: np.ndarray) -> float:
    return (
        W[0, 0] * e0 * e0
        + W[1, 1] * e1 * e1
        + W[2, 2] * e2 * e2
        + 2.0 * (W[0, 1] * e0 * e1 + W[0, 2] * e0 * e2 + W[1, 2] * e1 * e2)
    )


# The Heun step x+ = x + dt/2 (r1 + r2), r1 = rhs(x), r2 = rhs(x + dt r1), input held, is written once, in
# these two helpers; every kernel runs it as (unpacked: a ``*`` call would build a tuple holding ``p``)
#     r1 = rhs(th, om, a, u, p)
#     tp, op, cp = _heun_predict(th, om, a, r1, dt)
#     r2 = rhs(tp, op, cp, u, p)
#     th, om, a = _heun_correct(th, om, a, r1, r2, h2)          # h2 = dt/2
# so the arithmetic (and its order: results are bit-for-bit the same in all kernels) is defined here only. The
# model calls stay in the kernels on purpose: a helper that also called ``rhs`` would need either a
# dispatcher argument (callers no longer cacheable), numba-IR inlining (a reference-count pair on ``p`` per
# stage, +5 % per forward simulation) or an ordinary call (+5 to +15 %, the Jacobian tuples go through memory).


@numba.njit(cache=True, inline="always")
def _heun_predict(th: float, om: float, a: float, r1: tuple[float, ...], dt: float) -> tuple[float, float, float]:
    """Euler predictor of the Heun step: the point ``x + dt r1`` at which ``r2`` is evaluated."""
    return th + dt * r1[0], om + dt * r1[1], a + dt * r1[2]


@numba.njit(cache=True, inline="always")
def _heun_correct(
    th: float, om: float, a: float, r1: tuple[float, ...], r2: tuple[float, ...], h2: float
) -> tuple[float, float, float]:
    """Trapezoidal corrector of the Heun step: the next state ``x + h2 (r1 + r2)``, ``h2 = dt/2``."""
    return th + h2 * (r1[0] + r2[0]), om + h2 * (r1[1] + r2[1]), a + h2 * (r1[2] + r2[2])


@numba.njit(cache=True)
def _clip(v: float, lo: float, hi: float) -> float:
    if v < lo:
        return lo
    if v > hi:
        return hi
    return v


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
    """Simulate the Heun map from ``x0`` under ``u`` into ``X`` (N+1, 3) and return J (``wf`` unused: the
    3-state model has no fitness to weigh)."""
    N = u.shape[0]
    th, om, a = x0[0], x0[1], x0[2]
    X[0, 0], X[0, 1], X[0, 2] = th, om, a
    h2 = 0.5 * dt
    lprev = _quad(th - xdes[0, 0], om - xdes[0, 1], a - xdes[0, 2], Q)
    J = 0.0
    for k in range(N):
        uk = u[k]
        r1 = f(th, om, a, uk, p)
        tph, oph, cph = _heun_predict(th, om, a, r1, dt)
        r2 = f(tph, oph, cph, uk, p)
        th, om, a = _heun_correct(th, om, a, r1, r2, h2)
        X[k + 1, 0], X[k + 1, 1], X[k + 1, 2] = th, om, a
        lnext = _quad(th - xdes[k + 1, 0], om - xdes[k + 1, 1], a - xdes[k + 1, 2], Q)
        e0 = uk - udes[k]
        e1 = uk - udes[k + 1]
        J += h2 * (lprev + lnext + R * (e0 * e0 + e1 * e1))
        lprev = lnext
    return J + _quad(th - xdes[N, 0], om - xdes[N, 1], a - xdes[N, 2], P)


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
    """J at the three trial inputs ``clip(u - a_i d)``, simulated side by side in one loop (the three
    trajectories are independent, so the processor overlaps their transcendental-function latencies)."""
    N = u.shape[0]
    h2 = 0.5 * dt
    t0 = t1 = t2 = x0[0]
    o0 = o1 = o2 = x0[1]
    c0 = c1 = c2 = x0[2]
    l0 = _quad(t0 - xdes[0, 0], o0 - xdes[0, 1], c0 - xdes[0, 2], Q)
    lp0 = lp1 = lp2 = l0
    J0 = J1 = J2 = 0.0
    for k in range(N):
        v0 = _clip(u[k] - a0 * d[k], umin, umax)
        v1 = _clip(u[k] - a1 * d[k], umin, umax)
        v2 = _clip(u[k] - a2 * d[k], umin, umax)
        # the Heun step of the three trials, stage by stage (independent model calls side by side)
        r0 = f(t0, o0, c0, v0, p)
        r1 = f(t1, o1, c1, v1, p)
        r2 = f(t2, o2, c2, v2, p)
        tp0, op0, cp0 = _heun_predict(t0, o0, c0, r0, dt)
        s0 = f(tp0, op0, cp0, v0, p)
        tp1, op1, cp1 = _heun_predict(t1, o1, c1, r1, dt)
        s1 = f(tp1, op1, cp1, v1, p)
        tp2, op2, cp2 = _heun_predict(t2, o2, c2, r2, dt)
        s2 = f(tp2, op2, cp2, v2, p)
        t0, o0, c0 = _heun_correct(t0, o0, c0, r0, s0, h2)
        t1, o1, c1 = _heun_correct(t1, o1, c1, r1, s1, h2)
        t2, o2, c2 = _heun_correct(t2, o2, c2, r2, s2, h2)
        xd0, xd1, xd2 = xdes[k + 1, 0], xdes[k + 1, 1], xdes[k + 1, 2]
        ln0 = _quad(t0 - xd0, o0 - xd1, c0 - xd2, Q)
        ln1 = _quad(t1 - xd0, o1 - xd1, c1 - xd2, Q)
        ln2 = _quad(t2 - xd0, o2 - xd1, c2 - xd2, Q)
        ua = udes[k]
        ub = udes[k + 1]
        J0 += h2 * (lp0 + ln0 + R * ((v0 - ua) ** 2 + (v0 - ub) ** 2))
        J1 += h2 * (lp1 + ln1 + R * ((v1 - ua) ** 2 + (v1 - ub) ** 2))
        J2 += h2 * (lp2 + ln2 + R * ((v2 - ua) ** 2 + (v2 - ub) ** 2))
        lp0, lp1, lp2 = ln0, ln1, ln2
    xd0, xd1, xd2 = xdes[N, 0], xdes[N, 1], xdes[N, 2]
    J0 += _quad(t0 - xd0, o0 - xd1, c0 - xd2, P)
    J1 += _quad(t1 - xd0, o1 - xd1, c1 - xd2, P)
    J2 += _quad(t2 - xd0, o2 - xd1, c2 - xd2, P)
    return J0, J1, J2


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
    """As :func:`forward_cost`, also storing the Jacobians at both Heun stages in ``J1``, ``J2`` (N, 12)."""
    N = u.shape[0]
    th, om, a = x0[0], x0[1], x0[2]
    X[0, 0], X[0, 1], X[0, 2] = th, om, a
    h2 = 0.5 * dt
    lprev = _quad(th - xdes[0, 0], om - xdes[0, 1], a - xdes[0, 2], Q)
    J = 0.0
    for k in range(N):
        uk = u[k]
        r1 = fjac(th, om, a, uk, p)
        tph, oph, cph = _heun_predict(th, om, a, r1, dt)
        r2 = fjac(tph, oph, cph, uk, p)
        for i in range(NJ):
            J1[k, i] = r1[3 + i]
            J2[k, i] = r2[3 + i]
        th, om, a = _heun_correct(th, om, a, r1, r2, h2)
        X[k + 1, 0], X[k + 1, 1], X[k + 1, 2] = th, om, a
        lnext = _quad(th - xdes[k + 1, 0], om - xdes[k + 1, 1], a - xdes[k + 1, 2], Q)
        e0 = uk - udes[k]
        e1 = uk - udes[k + 1]
        J += h2 * (lprev + lnext + R * (e0 * e0 + e1 * e1))
        lprev = lnext
    return J + _quad(th - xdes[N, 0], om - xdes[N, 1], a - xdes[N, 2], P)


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
    # mu = dJ/dx_N = 2 P e_N + dt/2 * 2 Q e_N
    e0 = X[N, 0] - xdes[N, 0]
    e1 = X[N, 1] - xdes[N, 1]
    e2 = X[N, 2] - xdes[N, 2]
    m0 = 2.0 * (P[0, 0] * e0 + P[0, 1] * e1 + P[0, 2] * e2) + dt * (Q[0, 0] * e0 + Q[0, 1] * e1 + Q[0, 2] * e2)
    m1 = 2.0 * (P[1, 0] * e0 + P[1, 1] * e1 + P[1, 2] * e2) + dt * (Q[1, 0] * e0 + Q[1, 1] * e1 + Q[1, 2] * e2)
    m2 = 2.0 * (P[2, 0] * e0 + P[2, 1] * e1 + P[2, 2] * e2) + dt * (Q[2, 0] * e0 + Q[2, 1] * e1 + Q[2, 2] * e2)
    for k in range(N - 1, -1, -1):
        # v = A2' mu ; w = mu + dt v   (A stored row-major: A[i, j] = J[k, 3 i + j]; B = J[k, 9 + i])
        v0 = J2[k, 0] * m0 + J2[k, 3] * m1 + J2[k, 6] * m2
        v1 = J2[k, 1] * m0 + J2[k, 4] * m1 + J2[k, 7] * m2
        v2 = J2[k, 2] * m0 + J2[k, 5] * m1 + J2[k, 8] * m2
        w0 = m0 + dt * v0
        w1 = m1 + dt * v1
        w2 = m2 + dt * v2
        uk = u[k]
        g[k] = dt * R * ((uk - udes[k]) + (uk - udes[k + 1])) + h2 * (
            J1[k, 9] * w0 + J1[k, 10] * w1 + J1[k, 11] * w2 + J2[k, 9] * m0 + J2[k, 10] * m1 + J2[k, 11] * m2
        )
        if k > 0:
            # mu <- Phi_x' mu + 2 dt Q e_k = mu + dt/2 (v + A1' w) + 2 dt Q e_k
            e0 = X[k, 0] - xdes[k, 0]
            e1 = X[k, 1] - xdes[k, 1]
            e2 = X[k, 2] - xdes[k, 2]
            n0 = (
                m0
                + h2 * (v0 + J1[k, 0] * w0 + J1[k, 3] * w1 + J1[k, 6] * w2)
                + 2.0 * dt * (Q[0, 0] * e0 + Q[0, 1] * e1 + Q[0, 2] * e2)
            )
            n1 = (
                m1
                + h2 * (v1 + J1[k, 1] * w0 + J1[k, 4] * w1 + J1[k, 7] * w2)
                + 2.0 * dt * (Q[1, 0] * e0 + Q[1, 1] * e1 + Q[1, 2] * e2)
            )
            n2 = (
                m2
                + h2 * (v2 + J1[k, 2] * w0 + J1[k, 5] * w1 + J1[k, 8] * w2)
                + 2.0 * dt * (Q[2, 0] * e0 + Q[2, 1] * e1 + Q[2, 2] * e2)
            )
            m0, m1, m2 = n0, n1, n2


@numba.njit(cache=True)
def simulate(x0: np.ndarray, u: np.ndarray, p: np.ndarray, dt: float, X: np.ndarray) -> None:
    """Heun simulation of the controller's model (input held) into ``X`` (N+1, 3)."""
    N = u.shape[0]
    th, om, a = x0[0], x0[1], x0[2]
    X[0, 0], X[0, 1], X[0, 2] = th, om, a
    h2 = 0.5 * dt
    for k in range(N):
        r1 = f(th, om, a, u[k], p)
        tph, oph, cph = _heun_predict(th, om, a, r1, dt)
        r2 = f(tph, oph, cph, u[k], p)
        th, om, a = _heun_correct(th, om, a, r1, r2, h2)
        X[k + 1, 0], X[k + 1, 1], X[k + 1, 2] = th, om, a
