"""numba kernels of the gradient-projection method (GRAMPC-style) for the discrete OCP of spec/nmpc.md.

Kept together and small. Each kernel only computes: the Python wrappers in :mod:`fesmpc.control.gpm` validate,
allocate the workspace once and call :func:`gpm_solve`. The model functions come from the kernel module of the
muscle model (bound by :func:`fesmpc.model.kernels.bind`); the controller's model has the 3 states
``[theta, omega, a]``, and the hot loops work on scalars and flat arrays (no array views are created per
stage, so nothing is reference-counted or allocated inside the loops).

Discrete problem (stage k = 0..N-1, input held over a stage, Heun step, trapezoidal stage cost):
    x_{k+1} = x_k + dt/2 (f(x_k, u_k) + f(x_k + dt f(x_k, u_k), u_k))
    J = sum_k dt/2 (l(x_k, u_k, k) + l(x_{k+1}, u_k, k+1)) + (x_N - xd_N)' P (x_N - xd_N)
    l(x, u, k) = (x - xd_k)' Q (x - xd_k) + R (u - ud_k)^2
The gradient is the exact gradient of this J (the adjoint of the Heun map).
"""

import math

import numba

from fesmpc.model._kernels_hill import f3 as f, fjac3 as fjac

# indices into the float options vector `opt`
O_DT, O_UMIN, O_UMAX, O_R, O_MAXIT, O_TOL, O_METHOD = 0, 1, 2, 3, 4, 5, 6
O_LS_MIN, O_LS_MAX, O_LS_ADAPT, O_LS_TOL, O_BB_MIN, O_BB_MAX = 7, 8, 9, 10, 11, 12
O_LS_INIT, O_LS_IVL = 13, 14  # the initial interval: middle, relative half-width
N_OPT = 15
# indices into the persistent line-search state `lss`
S_LO, S_MID, S_HI, S_FIT, S_BB = 0, 1, 2, 3, 4
N_LSS = 5
# indices into the diagnostics output `diag`
D_J, D_ITER, D_GNORM, D_STEP, D_J0, D_NFWD, D_CONV = 0, 1, 2, 3, 4, 5, 6
N_DIAG = 7
# columns of the Jacobian storage: A row-major (9), then B (3)
NJ = 12


# layout of the small-vector argument `S` of gpm_solve: x0 | opt | lss | diag
S_X0 = 0
S_OPT = 3
S_LSS = S_OPT + N_OPT
S_DIAG = S_LSS + N_LSS
N_S = S_DIAG + N_DIAG


def workspace_size(N):
    """Length of the flat workspace of :func:`gpm_solve` for horizon ``N``."""
    return 2 * (N + 1) * 3 + 2 * N * NJ + 7 * N


@numba.njit(cache=True)
def workspace_views(ws, N):
    """Views ``X (N+1, 3), Xt (N+1, 3), J1 (N, 12), J2 (N, 12), V (7, N)`` of the flat workspace."""
    o = 0
    X = ws[o:o + (N + 1) * 3].reshape((N + 1, 3))
    o += (N + 1) * 3
    Xt = ws[o:o + (N + 1) * 3].reshape((N + 1, 3))
    o += (N + 1) * 3
    J1 = ws[o:o + N * NJ].reshape((N, NJ))
    o += N * NJ
    J2 = ws[o:o + N * NJ].reshape((N, NJ))
    o += N * NJ
    V = ws[o:o + 7 * N].reshape((7, N))
    return X, Xt, J1, J2, V


@numba.njit(cache=True)
def _quad(e0, e1, e2, W):
    return (
        W[0, 0] * e0 * e0 + W[1, 1] * e1 * e1 + W[2, 2] * e2 * e2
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
def _heun_predict(th, om, a, r1, dt):
    """Euler predictor of the Heun step: the point ``x + dt r1`` at which ``r2`` is evaluated."""
    return th + dt * r1[0], om + dt * r1[1], a + dt * r1[2]


@numba.njit(cache=True, inline="always")
def _heun_correct(th, om, a, r1, r2, h2):
    """Trapezoidal corrector of the Heun step: the next state ``x + h2 (r1 + r2)``, ``h2 = dt/2``."""
    return th + h2 * (r1[0] + r2[0]), om + h2 * (r1[1] + r2[1]), a + h2 * (r1[2] + r2[2])


@numba.njit(cache=True)
def forward_cost(x0, u, xdes, udes, p, Q, P, R, dt, X):
    """Simulate the Heun map from ``x0`` under ``u`` into ``X`` (N+1, 3) and return J."""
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
def _clip(v, lo, hi):
    if v < lo:
        return lo
    if v > hi:
        return hi
    return v


@numba.njit(cache=True)
def forward_cost3(x0, u, d, a0, a1, a2, umin, umax, xdes, udes, p, Q, P, R, dt):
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
def forward_jac(x0, u, xdes, udes, p, Q, P, R, dt, X, J1, J2):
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
def backward_gradient(u, xdes, udes, Q, P, R, dt, X, J1, J2, g):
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
            n0 = m0 + h2 * (v0 + J1[k, 0] * w0 + J1[k, 3] * w1 + J1[k, 6] * w2) + 2.0 * dt * (
                Q[0, 0] * e0 + Q[0, 1] * e1 + Q[0, 2] * e2)
            n1 = m1 + h2 * (v1 + J1[k, 1] * w0 + J1[k, 4] * w1 + J1[k, 7] * w2) + 2.0 * dt * (
                Q[1, 0] * e0 + Q[1, 1] * e1 + Q[1, 2] * e2)
            n2 = m2 + h2 * (v2 + J1[k, 2] * w0 + J1[k, 5] * w1 + J1[k, 8] * w2) + 2.0 * dt * (
                Q[2, 0] * e0 + Q[2, 1] * e1 + Q[2, 2] * e2)
            m0, m1, m2 = n0, n1, n2


@numba.njit(cache=True)
def project_step(u, d, alpha, umin, umax, out):
    """``out = clip(u - alpha d, umin, umax)``."""
    for k in range(u.shape[0]):
        v = u[k] - alpha * d[k]
        if v < umin:
            v = umin
        elif v > umax:
            v = umax
        out[k] = v


@numba.njit(cache=True)
def projected_gradient_norm(u, g, umin, umax):
    """Euclidean norm of the gradient components not blocked by an active bound."""
    s = 0.0
    for k in range(u.shape[0]):
        gk = g[k]
        if (u[k] <= umin and gk > 0.0) or (u[k] >= umax and gk < 0.0):
            continue
        s += gk * gk
    return math.sqrt(s)


@numba.njit(cache=True)
def _shift(v):
    for k in range(v.shape[0] - 1):
        v[k] = v[k + 1]


@numba.njit(cache=True)
def _copy(src, dst):
    for k in range(src.shape[0]):
        dst[k] = src[k]


@numba.njit(cache=True)
def _copy_states(src, dst):
    for k in range(src.shape[0]):
        dst[k, 0] = src[k, 0]
        dst[k, 1] = src[k, 1]
        dst[k, 2] = src[k, 2]


@numba.njit(cache=True)
def fit_quadratic(a0, a1, a2, J0, J1, J2):
    """Vertex of the parabola through three (alpha, J) points, clipped to [a0, a2]; the best point if the
    parabola is not convex."""
    d01 = a0 - a1
    d02 = a0 - a2
    d12 = a1 - a2
    c2 = (J0 / (d01 * d02)) - (J1 / (d01 * d12)) + (J2 / (d02 * d12))
    if c2 > 0.0:
        c1 = (J1 - J0) / (a1 - a0) - c2 * (a0 + a1)
        a = -c1 / (2.0 * c2)
        if a < a0:
            a = a0
        elif a > a2:
            a = a2
        return a
    if J0 <= J1 and J0 <= J2:
        return a0
    if J1 <= J2:
        return a1
    return a2


@numba.njit(cache=True)
def _adapt_interval(lss, opt):
    """GRAMPC's interval adaptation: move the three trial steps up (down) by ``ls_adapt`` if the last fitted
    step lay at the upper (lower) edge of the interval, within ``[ls_min, ls_max]``."""
    lo = lss[S_LO]
    hi = lss[S_HI]
    fit = lss[S_FIT]
    width = hi - lo
    if fit >= lo + (1.0 - opt[O_LS_TOL]) * width and hi * opt[O_LS_ADAPT] <= opt[O_LS_MAX]:
        lss[S_LO] *= opt[O_LS_ADAPT]
        lss[S_MID] *= opt[O_LS_ADAPT]
        lss[S_HI] *= opt[O_LS_ADAPT]
    elif fit <= lo + opt[O_LS_TOL] * width and lo / opt[O_LS_ADAPT] >= opt[O_LS_MIN]:
        lss[S_LO] /= opt[O_LS_ADAPT]
        lss[S_MID] /= opt[O_LS_ADAPT]
        lss[S_HI] /= opt[O_LS_ADAPT]


@numba.njit(cache=True)
def _adaptive_step(x0, u, d, ut, J, last, xdes, udes, p, Q, P, R, dt, umin, umax, X, Xt, J1, J2, opt, lss):
    """One iteration of the adaptive line search on ``u`` (in place) along ``d``, from cost ``J``.

    Three trial steps, a quadratic fit, never a cost increase: the fitted step if it is no worse than the
    trials, else the best trial, else no step (and the interval shrinks). Returns ``(J, step, forward
    simulations, collapsed)``; ``collapsed``: no decrease anywhere although the interval cannot shrink any
    further, so that the next iteration would be this one again (the state is unchanged).
    """
    _adapt_interval(lss, opt)
    a0, a1, a2 = lss[S_LO], lss[S_MID], lss[S_HI]
    Jt0, Jt1, Jt2 = forward_cost3(x0, u, d, a0, a1, a2, umin, umax, xdes, udes, p, Q, P, R, dt)
    nfwd = 4
    best_a = 0.0
    best_J = J
    if Jt0 < best_J:
        best_a, best_J = a0, Jt0
    if Jt1 < best_J:
        best_a, best_J = a1, Jt1
    if Jt2 < best_J:
        best_a, best_J = a2, Jt2
    a_fit = fit_quadratic(a0, a1, a2, Jt0, Jt1, Jt2)
    lss[S_FIT] = a_fit
    project_step(u, d, a_fit, umin, umax, ut)
    if last:
        Jn = forward_cost(x0, ut, xdes, udes, p, Q, P, R, dt, Xt)
    else:
        Jn = forward_jac(x0, ut, xdes, udes, p, Q, P, R, dt, Xt, J1, J2)
    if Jn <= best_J:
        _copy(ut, u)
        _copy_states(Xt, X)
        return Jn, a_fit, nfwd, False
    # the fitted step is worse than a trial (or than staying): take the best point seen
    if best_a > 0.0:
        project_step(u, d, best_a, umin, umax, u)
    if best_a > 0.0 or not last:
        if last:
            J = forward_cost(x0, u, xdes, udes, p, Q, P, R, dt, X)
        else:
            J = forward_jac(x0, u, xdes, udes, p, Q, P, R, dt, X, J1, J2)
        nfwd += 1
    if best_a == 0.0:
        lss[S_FIT] = lss[S_LO]  # no decrease anywhere: shrink the interval next time
    return J, best_a, nfwd, best_a == 0.0 and lss[S_LO] / opt[O_LS_ADAPT] < opt[O_LS_MIN]


@numba.njit(cache=True)
def _bb_step(x0, u, d, up, dp, last, xdes, udes, p, Q, P, R, dt, umin, umax, X, J1, J2, opt, lss):
    """One Barzilai-Borwein step (BB2: s'y / y'y, from the previous iterate ``up`` and direction ``dp``) on
    ``u`` in place; without a usable pair the last step ``lss[S_BB]``. Returns ``(J, step)``."""
    N = u.shape[0]
    a = lss[S_BB]
    sy = 0.0
    yy = 0.0
    for k in range(N):
        sk = u[k] - up[k]
        yk = d[k] - dp[k]
        sy += sk * yk
        yy += yk * yk
    if sy > 0.0 and yy > 0.0:
        a = sy / yy
    if a < opt[O_BB_MIN]:
        a = opt[O_BB_MIN]
    elif a > opt[O_BB_MAX]:
        a = opt[O_BB_MAX]
    lss[S_BB] = a
    _copy(u, up)
    _copy(d, dp)
    project_step(u, d, a, umin, umax, u)
    if last:
        return forward_cost(x0, u, xdes, udes, p, Q, P, R, dt, X), a
    return forward_jac(x0, u, xdes, udes, p, Q, P, R, dt, X, J1, J2), a


@numba.njit(cache=True)
def _hand_over(u, d, up, dp, lss, opt):
    """Offline mode, the adaptive line search collapsed: go on with Barzilai-Borwein steps, which need no cost
    comparisons (the pair ``up, dp = u, d`` makes the first one ``lss[S_BB]``), and restart the interval for the
    next solve."""
    _copy(u, up)
    _copy(d, dp)
    mid = opt[O_LS_INIT]
    lss[S_LO] = mid * (1 - opt[O_LS_IVL])
    lss[S_MID] = mid
    lss[S_HI] = mid * (1 + opt[O_LS_IVL])
    lss[S_FIT] = mid


@numba.njit(cache=True)
def gpm_solve(S, u, xdes, udes, p, Q, P, ws, shift):
    """Run the gradient iterations on ``u`` in place (``u`` is the warm start).

    ``S`` packs (few arguments keep the call cheap) the initial state ``x0`` (3), the settings ``opt``
    (O_* indices), the step-size state ``lss`` that persists across control steps (S_* indices) and the
    diagnostics ``diag`` it writes (D_* indices); ``ws`` is the flat workspace (:func:`workspace_size`). Method 0:
    adaptive line search (:func:`_adaptive_step`); method 1: Barzilai-Borwein step (:func:`_bb_step`).
    Real-time mode (``opt[O_TOL] <= 0``): exactly ``opt[O_MAXIT]`` iterations. Offline mode: until the
    projected gradient norm is at most ``opt[O_TOL]``; there, once the adaptive line search has collapsed
    (near the optimum the cost changes of its trial steps fall below the rounding of J, it sees no decrease,
    shrinks its interval to ``ls_min`` and would stay put), the remaining iterations take Barzilai-Borwein
    steps (:func:`_hand_over`). With ``shift`` the warm start is first shifted by one sample (the previous
    control step's solution).
    """
    N = u.shape[0]
    x0 = S[S_X0:S_OPT]
    opt = S[S_OPT:S_LSS]
    lss = S[S_LSS:S_DIAG]
    diag = S[S_DIAG:N_S]
    X, Xt, J1, J2, V = workspace_views(ws, N)
    dt = opt[O_DT]
    umin = opt[O_UMIN]
    umax = opt[O_UMAX]
    R = opt[O_R]
    max_iter = int(opt[O_MAXIT])
    tol = opt[O_TOL]
    adaptive = int(opt[O_METHOD]) == 0
    inv_dt = 1.0 / dt
    g = V[0]
    d = V[1]
    ut = V[2]
    up = V[3]
    dp = V[4]
    if shift:
        _shift(u)
        _shift(up)
        _shift(dp)
    project_step(u, u, 0.0, umin, umax, u)
    J = forward_jac(x0, u, xdes, udes, p, Q, P, R, dt, X, J1, J2)
    diag[D_J0] = J
    nfwd = 1
    it = 0
    gnorm = 0.0
    alpha = 0.0
    converged = 0.0
    while it < max_iter:
        backward_gradient(u, xdes, udes, Q, P, R, dt, X, J1, J2, g)
        # search direction: the gradient per unit time (GRAMPC's dH/du scaling)
        for k in range(N):
            d[k] = g[k] * inv_dt
        gnorm = projected_gradient_norm(u, d, umin, umax)
        if tol > 0.0 and gnorm <= tol:
            converged = 1.0
            break
        last = it == max_iter - 1 and tol <= 0.0
        if adaptive:
            J, alpha, n, collapsed = _adaptive_step(x0, u, d, ut, J, last, xdes, udes, p, Q, P, R, dt, umin, umax,
                                                    X, Xt, J1, J2, opt, lss)
            nfwd += n
            if collapsed and tol > 0.0:
                _hand_over(u, d, up, dp, lss, opt)
                adaptive = False
        else:
            J, alpha = _bb_step(x0, u, d, up, dp, last, xdes, udes, p, Q, P, R, dt, umin, umax, X, J1, J2, opt, lss)
            nfwd += 1
        it += 1
    diag[D_J] = J
    diag[D_ITER] = it
    diag[D_GNORM] = gnorm
    diag[D_STEP] = alpha
    diag[D_NFWD] = nfwd
    diag[D_CONV] = converged


@numba.njit(cache=True)
def gradient(x0, u, xdes, udes, p, Q, P, R, dt, X, J1, J2, g_out):
    """J and its exact gradient dJ/du (not scaled) at ``u``; for checks and offline use."""
    J = forward_jac(x0, u, xdes, udes, p, Q, P, R, dt, X, J1, J2)
    backward_gradient(u, xdes, udes, Q, P, R, dt, X, J1, J2, g_out)
    return J


@numba.njit(cache=True)
def simulate(x0, u, p, dt, X):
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
