"""numba kernels of the gradient-projection method (GRAMPC-style) for the discrete OCP of spec/nmpc.md.

Kept together and small. Each kernel only computes: the Python wrappers in :mod:`fesmpc.control.gpm` validate,
allocate the workspace once and call :func:`gpm_solve`. These are the iterations (projected gradient step,
adaptive line search or Barzilai-Borwein step, warm start); the stages of the problem (simulation, cost, its
exact gradient by the adjoint of the Heun map) come from a stage module that defines ``NX``, ``NJ``,
``forward_cost``, ``forward_cost3``, ``forward_jac``, ``backward_gradient`` and ``simulate``:
:mod:`fesmpc.control._gpm_stages3` (the chapter's 3 states ``[theta, omega, a]``) as written here, or
:mod:`fesmpc.control._gpm_stages4` (with the fitness ``mu``), which
:func:`fesmpc.control.gpm.solver_kernels` binds in place of the import below. The hot loops work on scalars
and flat arrays (no array views are created per stage, so nothing is reference-counted or allocated inside
the loops).
"""

import math

import numba

from fesmpc.control._gpm_stages3 import NJ, NX, backward_gradient, forward_cost, forward_cost3, forward_jac, simulate  # noqa: F401

# indices into the float options vector `opt`
O_DT, O_UMIN, O_UMAX, O_R, O_MAXIT, O_TOL, O_METHOD = 0, 1, 2, 3, 4, 5, 6
O_LS_MIN, O_LS_MAX, O_LS_ADAPT, O_LS_TOL, O_BB_MIN, O_BB_MAX = 7, 8, 9, 10, 11, 12
O_LS_INIT, O_LS_IVL = 13, 14  # the initial interval: middle, relative half-width
O_WFAT = 15  # weight on the predicted loss of fitness (4-state problem only)
N_OPT = 16
# indices into the persistent line-search state `lss`
S_LO, S_MID, S_HI, S_FIT, S_BB = 0, 1, 2, 3, 4
N_LSS = 5
# indices into the diagnostics output `diag`
D_J, D_ITER, D_GNORM, D_STEP, D_J0, D_NFWD, D_CONV = 0, 1, 2, 3, 4, 5, 6
N_DIAG = 7
# layout of the small-vector argument `S` of gpm_solve: x0 | opt | lss | diag
S_X0 = 0
S_OPT = S_X0 + NX
S_LSS = S_OPT + N_OPT
S_DIAG = S_LSS + N_LSS
N_S = S_DIAG + N_DIAG


def workspace_size(N):
    """Length of the flat workspace of :func:`gpm_solve` for horizon ``N``."""
    return 2 * (N + 1) * NX + 2 * N * NJ + 7 * N


@numba.njit(cache=True)
def workspace_views(ws, N):
    """Views ``X (N+1, NX), Xt (N+1, NX), J1 (N, NJ), J2 (N, NJ), V (7, N)`` of the flat workspace."""
    o = 0
    X = ws[o:o + (N + 1) * NX].reshape((N + 1, NX))
    o += (N + 1) * NX
    Xt = ws[o:o + (N + 1) * NX].reshape((N + 1, NX))
    o += (N + 1) * NX
    J1 = ws[o:o + N * NJ].reshape((N, NJ))
    o += N * NJ
    J2 = ws[o:o + N * NJ].reshape((N, NJ))
    o += N * NJ
    V = ws[o:o + 7 * N].reshape((7, N))
    return X, Xt, J1, J2, V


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
        for i in range(NX):
            dst[k, i] = src[k, i]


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
def _adaptive_step(x0, u, d, ut, J, last, xdes, udes, p, Q, P, R, wf, dt, umin, umax, X, Xt, J1, J2, opt, lss):
    """One iteration of the adaptive line search on ``u`` (in place) along ``d``, from cost ``J``.

    Three trial steps, a quadratic fit, never a cost increase: the fitted step if it is no worse than the
    trials, else the best trial, else no step (and the interval shrinks). Returns ``(J, step, forward
    simulations, collapsed)``; ``collapsed``: no decrease anywhere although the interval cannot shrink any
    further, so that the next iteration would be this one again (the state is unchanged).
    """
    _adapt_interval(lss, opt)
    a0, a1, a2 = lss[S_LO], lss[S_MID], lss[S_HI]
    Jt0, Jt1, Jt2 = forward_cost3(x0, u, d, a0, a1, a2, umin, umax, xdes, udes, p, Q, P, R, wf, dt)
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
        Jn = forward_cost(x0, ut, xdes, udes, p, Q, P, R, wf, dt, Xt)
    else:
        Jn = forward_jac(x0, ut, xdes, udes, p, Q, P, R, wf, dt, Xt, J1, J2)
    if Jn <= best_J:
        _copy(ut, u)
        _copy_states(Xt, X)
        return Jn, a_fit, nfwd, False
    # the fitted step is worse than a trial (or than staying): take the best point seen
    if best_a > 0.0:
        project_step(u, d, best_a, umin, umax, u)
    if best_a > 0.0 or not last:
        if last:
            J = forward_cost(x0, u, xdes, udes, p, Q, P, R, wf, dt, X)
        else:
            J = forward_jac(x0, u, xdes, udes, p, Q, P, R, wf, dt, X, J1, J2)
        nfwd += 1
    if best_a == 0.0:
        lss[S_FIT] = lss[S_LO]  # no decrease anywhere: shrink the interval next time
    return J, best_a, nfwd, best_a == 0.0 and lss[S_LO] / opt[O_LS_ADAPT] < opt[O_LS_MIN]


@numba.njit(cache=True)
def _bb_step(x0, u, d, up, dp, last, xdes, udes, p, Q, P, R, wf, dt, umin, umax, X, J1, J2, opt, lss):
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
        return forward_cost(x0, u, xdes, udes, p, Q, P, R, wf, dt, X), a
    return forward_jac(x0, u, xdes, udes, p, Q, P, R, wf, dt, X, J1, J2), a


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

    ``S`` packs (few arguments keep the call cheap) the initial state ``x0`` (NX), the settings ``opt``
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
    wf = opt[O_WFAT]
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
    J = forward_jac(x0, u, xdes, udes, p, Q, P, R, wf, dt, X, J1, J2)
    diag[D_J0] = J
    nfwd = 1
    it = 0
    gnorm = 0.0
    alpha = 0.0
    converged = 0.0
    while it < max_iter:
        backward_gradient(u, xdes, udes, Q, P, R, wf, dt, X, J1, J2, g)
        # search direction: the gradient per unit time (GRAMPC's dH/du scaling)
        for k in range(N):
            d[k] = g[k] * inv_dt
        gnorm = projected_gradient_norm(u, d, umin, umax)
        if tol > 0.0 and gnorm <= tol:
            converged = 1.0
            break
        last = it == max_iter - 1 and tol <= 0.0
        if adaptive:
            J, alpha, n, collapsed = _adaptive_step(x0, u, d, ut, J, last, xdes, udes, p, Q, P, R, wf, dt, umin, umax,
                                                    X, Xt, J1, J2, opt, lss)
            nfwd += n
            if collapsed and tol > 0.0:
                _hand_over(u, d, up, dp, lss, opt)
                adaptive = False
        else:
            J, alpha = _bb_step(x0, u, d, up, dp, last, xdes, udes, p, Q, P, R, wf, dt, umin, umax, X, J1, J2, opt, lss)
            nfwd += 1
        it += 1
    diag[D_J] = J
    diag[D_ITER] = it
    diag[D_GNORM] = gnorm
    diag[D_STEP] = alpha
    diag[D_NFWD] = nfwd
    diag[D_CONV] = converged


@numba.njit(cache=True)
def gradient(x0, u, xdes, udes, p, Q, P, R, wf, dt, X, J1, J2, g_out):
    """J and its exact gradient dJ/du (not scaled) at ``u``; for checks and offline use."""
    J = forward_jac(x0, u, xdes, udes, p, Q, P, R, wf, dt, X, J1, J2)
    backward_gradient(u, xdes, udes, Q, P, R, wf, dt, X, J1, J2, g_out)
    return J


