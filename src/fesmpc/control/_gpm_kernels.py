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
O_NT_SIGMA, O_NT_TRIALS = 16, 17  # Newton rule: Armijo constant, most trial steps of its backtracking
O_BB_CAUCHY = 18  # BB rule: the first iteration of a solve takes the Gauss-Newton Cauchy step (1) or the pair (0)
O_NT_DUTOL = 19  # Newton rule, real-time mode: converged once its step changes no input by more than this
N_OPT = 20
# indices into the persistent line-search state `lss`
S_LO, S_MID, S_HI, S_FIT, S_BB = 0, 1, 2, 3, 4
N_LSS = 5
# indices into the diagnostics output `diag`
D_J, D_ITER, D_GNORM, D_STEP, D_J0, D_NFWD, D_CONV, D_STOP = 0, 1, 2, 3, 4, 5, 6, 7
N_DIAG = 8
# D_STOP, why a real-time Newton solve stopped before max_iter (0: it did not): its step below the inputs'
# tolerance or predicting no decrease (converged), or no decrease found along its step or the gradient
NT_SMALL, NT_NO_DECREASE = 1, 2
# layout of the small-vector argument `S` of gpm_solve: x0 | opt | lss | diag
S_X0 = 0
S_OPT = S_X0 + NX
S_LSS = S_OPT + N_OPT
S_DIAG = S_LSS + N_LSS
N_S = S_DIAG + N_DIAG


# columns of the Newton rule's per-stage storage KG: the feedback law's gain K (NX) and feed-forward kappa, the
# stage's status (0 free, -1 fixed at the lower bound, 1 at the upper) and its step when fixed
NK = NX + 3
# the Newton rule's most Riccati sweeps per iteration (its primal-dual active set: one per guess)
N_PASSES = 6
# the Newton rule's scratch: S, A'S (NX x NX each), s, S B, A'S B (NX each)
N_SCRATCH = 2 * NX * NX + 3 * NX


def workspace_size(N):
    """Length of the flat workspace of :func:`gpm_solve` for horizon ``N``."""
    return 2 * (N + 1) * NX + 3 * N * NJ + 7 * N + N * NK + N_SCRATCH


@numba.njit(cache=True)
def workspace_views(ws, N):
    """Views ``X (N+1, NX), Xt (N+1, NX), J1 (N, NJ), J2 (N, NJ), V (7, N), GM (N, NJ), KG (N, NK), SC
    (N_SCRATCH,)`` of the flat workspace (``GM``: the Heun map's Jacobians per stage, ``KG`` the gains and
    ``SC`` the scratch of the Newton rule)."""
    o = 0
    X = ws[o : o + (N + 1) * NX].reshape((N + 1, NX))
    o += (N + 1) * NX
    Xt = ws[o : o + (N + 1) * NX].reshape((N + 1, NX))
    o += (N + 1) * NX
    J1 = ws[o : o + N * NJ].reshape((N, NJ))
    o += N * NJ
    J2 = ws[o : o + N * NJ].reshape((N, NJ))
    o += N * NJ
    V = ws[o : o + 7 * N].reshape((7, N))
    o += 7 * N
    GM = ws[o : o + N * NJ].reshape((N, NJ))
    o += N * NJ
    KG = ws[o : o + N * NK].reshape((N, NK))
    o += N * NK
    SC = ws[o : o + N_SCRATCH]
    return X, Xt, J1, J2, V, GM, KG, SC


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
def _cauchy_step(u, d, Q, P, R, dt, umin, umax, J1, J2, SC):
    """The step along ``-d`` that minimises the Gauss-Newton model of the cost, ``g'd_f / (d_f' H d_f)``, with
    ``d_f`` the components of ``d`` not blocked by an active bound and ``g = dt d`` the gradient; ``H d_f``
    from one pass of the linearised Heun map (the model's Jacobians at both Heun points, as ``forward_jac``
    stored them): no model evaluation. 0 where the curvature is not positive. ``SC``: scratch (3 NX)."""
    N = u.shape[0]
    h2 = 0.5 * dt
    nn = NX * NX
    dx = SC[0:NX]
    v1 = SC[NX : 2 * NX]
    nx_ = SC[2 * NX : 3 * NX]
    for i in range(NX):
        dx[i] = 0.0
    gd = 0.0
    curv = 0.0
    for k in range(N):
        dk = d[k]
        if (u[k] <= umin and dk > 0.0) or (u[k] >= umax and dk < 0.0):
            dk = 0.0
        gd += dt * dk * dk
        curv += 2.0 * dt * R * dk * dk
        for i in range(NX):  # v1 = A1 dx + B1 dk
            t = J1[k, nn + i] * dk
            for j in range(NX):
                t += J1[k, NX * i + j] * dx[j]
            v1[i] = t
        for i in range(NX):  # dx+ = dx + h2 (v1 + A2 (dx + dt v1) + B2 dk)
            t = J2[k, nn + i] * dk
            for j in range(NX):
                t += J2[k, NX * i + j] * (dx[j] + dt * v1[j])
            nx_[i] = dx[i] + h2 * (v1[i] + t)
        for i in range(NX):
            dx[i] = nx_[i]
        # the state weight of x_{k+1}: dt Q inside the horizon, dt/2 Q + P at its end
        w = 0.0
        for i in range(3):
            for j in range(3):
                wij = dt * Q[i, j] if k < N - 1 else h2 * Q[i, j] + P[i, j]
                w += dx[i] * wij * dx[j]
        curv += 2.0 * w
    if curv > 0.0 and gd > 0.0:
        return gd / curv
    return 0.0


@numba.njit(cache=True)
def _bb_step(x0, u, d, up, dp, first, last, xdes, udes, p, Q, P, R, wf, dt, umin, umax, X, J1, J2, SC, opt, lss):
    """One Barzilai-Borwein step (BB2: s'y / y'y, from the previous iterate ``up`` and direction ``dp``) on
    ``u`` in place; without a usable pair the last step ``lss[S_BB]``. With ``first`` (the first iteration
    after a change of the problem) the Gauss-Newton Cauchy step instead (:func:`_cauchy_step`): the pair
    would span two different problems, and the BB2 quotient of such a pair is no curvature of either (it
    collapses to tiny steps that the later pairs keep). Returns ``(J, step)``."""
    N = u.shape[0]
    a = lss[S_BB]
    if first:
        c = _cauchy_step(u, d, Q, P, R, dt, umin, umax, J1, J2, SC)
        if c > 0.0:
            a = c
    else:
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
def _heun_jacobians(J1, J2, dt, GM):
    """The Jacobians of the Heun map per stage, ``A_k = I + dt/2 (A1 + A2 (I + dt A1))`` and
    ``B_k = dt/2 (B1 + B2 + dt A2 B1)``, from the model's Jacobians at its two evaluation points (stored by
    ``forward_jac``), into ``GM`` (A row-major, then B)."""
    h2 = 0.5 * dt
    nn = NX * NX
    for k in range(J1.shape[0]):
        for i in range(NX):
            for j in range(NX):
                s = 0.0
                for m in range(NX):
                    s += J2[k, NX * i + m] * J1[k, NX * m + j]
                v = h2 * (J1[k, NX * i + j] + J2[k, NX * i + j] + dt * s)
                if i == j:
                    v += 1.0
                GM[k, NX * i + j] = v
            s = 0.0
            for m in range(NX):
                s += J2[k, NX * i + m] * J1[k, nn + m]
            GM[k, nn + i] = h2 * (J1[k, nn + i] + J2[k, nn + i] + dt * s)


@numba.njit(cache=True)
def _riccati_direction(u, g, xdes, udes, Q, P, R, wf, dt, umin, umax, X, GM, KG, SC, d):
    """The Gauss-Newton step of the OCP within the input box: the box-constrained quadratic model solved by a
    primal-dual active set, each guess of the active set by a Riccati sweep.

    The first guess fixes the inputs at a bound whose gradient points outward. A sweep backward over the
    linearised stages (the cost's exact quadratic weights) gives every stage's feedback law ``kappa_k + K_k dx``,
    the minimiser of its Q-function given the later stages' status (whatever the stage's own); the fixed
    stages enter the value function with their fixed step. The pass forward then applies each law clipped to
    the box from the state that results: a stage whose law leaves the box is fixed at the bound it crosses (its
    multiplier points outward), one whose law lies inside is free (a fixed stage whose multiplier points back
    into the box is released). When no stage changed status the step satisfies the model's KKT conditions: it
    is the box-constrained minimiser, so ``g' step < 0`` unless it is 0. Otherwise the sweep is repeated with
    the new guess, at most ``N_PASSES`` times in all; the step of the last pass is feasible but may then be no
    descent direction (the caller checks ``g' step``).

    Writes ``d`` such that ``clip(u - d)`` is the step (a clamped stage keeps in ``d`` its law's step, so that
    the line search's shorter trials ``clip(u - alpha d)`` follow the projection arc: a clamped input stays at
    its bound while the law still crosses it). Returns ``(g' step, largest |step_k|, exact)``, ``exact``: the
    active set was consistent (the step is the box-constrained minimiser). The weights act on the first three
    states; a fourth (the fitness) enters only the linear term ``-wf`` of the terminal cost."""
    N = u.shape[0]
    for k in range(N):
        if u[k] <= umin and g[k] > 0.0:
            KG[k, NX + 1] = -1.0
        elif u[k] >= umax and g[k] < 0.0:
            KG[k, NX + 1] = 1.0
        else:
            KG[k, NX + 1] = 0.0
        KG[k, NX + 2] = 0.0
    gd = 0.0
    dmax = 0.0
    changed = 1
    for _ in range(N_PASSES):
        _riccati_backward(u, xdes, udes, Q, P, R, wf, dt, X, GM, KG, SC)
        gd, dmax, changed = _riccati_forward(u, g, umin, umax, GM, KG, SC, d)
        if changed == 0:
            break
    return gd, dmax, changed == 0


@numba.njit(cache=True)
def _riccati_backward(u, xdes, udes, Q, P, R, wf, dt, X, GM, KG, SC):
    """The backward sweep of :func:`_riccati_direction`: every stage's feedback law ``K_k``, ``kappa_k`` into
    ``KG``; a fixed stage (``KG[k, NX + 1]`` nonzero) enters the value function with its step ``KG[k, NX + 2]``."""
    N = u.shape[0]
    nn = NX * NX
    h2 = 0.5 * dt
    S = SC[0:nn]
    AS = SC[nn : 2 * nn]
    s = SC[2 * nn : 2 * nn + NX]
    SB = SC[2 * nn + NX : 2 * nn + 2 * NX]
    ASB = SC[2 * nn + 2 * NX : 2 * nn + 3 * NX]
    # V_N(dx) = dx' S dx + 2 s' dx: the terminal weight h2 Q + P on the tracked states, -wf/2 on the fitness
    for i in range(nn):
        S[i] = 0.0
    for i in range(NX):
        s[i] = 0.0
    for i in range(3):
        e = 0.0
        for j in range(3):
            w = h2 * Q[i, j] + P[i, j]
            S[NX * i + j] = w
            e += w * (X[N, j] - xdes[N, j])
        s[i] = e
    if NX > 3:
        s[3] = -0.5 * wf
    q = dt * R  # the input's weight: r(u + du) = r(u) + 2 rho du + q du^2
    for k in range(N - 1, -1, -1):
        free = KG[k, NX + 1] == 0.0
        # SB = S B, AS = A' S, ASB = A' S B, H = q + B' S B, bs = B' s
        H = q
        bs = 0.0
        for i in range(NX):
            t = 0.0
            for j in range(NX):
                t += S[NX * i + j] * GM[k, nn + j]
            SB[i] = t
            H += GM[k, nn + i] * t
            bs += GM[k, nn + i] * s[i]
        for i in range(NX):
            for j in range(NX):
                t = 0.0
                for m in range(NX):
                    t += GM[k, NX * m + i] * S[NX * m + j]
                AS[NX * i + j] = t
        for i in range(NX):
            t = 0.0
            for m in range(NX):
                t += GM[k, NX * m + i] * SB[m]
            ASB[i] = t
        rho = h2 * R * (2.0 * u[k] - udes[k] - udes[k + 1])
        KG[k, NX] = -(rho + bs) / H
        for i in range(NX):
            KG[k, i] = -ASB[i] / H
        if k == 0:
            break
        # s <- A' s + c A'SB (c: kappa of a free stage, the fixed step of a fixed one)
        # S <- A' S A - free A'SB B'SA / H + W  (W = dt Q)
        c = KG[k, NX] if free else KG[k, NX + 2]
        for i in range(NX):
            t = 0.0
            for m in range(NX):
                t += GM[k, NX * m + i] * s[m]
            SB[i] = t  # A' s (SB reused)
        for i in range(NX):
            for j in range(NX):
                t = 0.0
                for m in range(NX):
                    t += AS[NX * i + m] * GM[k, NX * m + j]
                if free:
                    t -= ASB[i] * ASB[j] / H
                S[NX * i + j] = t
            s[i] = SB[i] + c * ASB[i]
        for i in range(3):
            e = 0.0
            for j in range(3):
                w = dt * Q[i, j]
                S[NX * i + j] += w
                e += w * (X[k, j] - xdes[k, j])
            s[i] += e


@numba.njit(cache=True)
def _riccati_forward(u, g, umin, umax, GM, KG, SC, d):
    """The forward pass of :func:`_riccati_direction`: ``dx_0 = 0``; at each stage its law ``kappa_k + K_k dx_k``
    clipped to the box (the stage's new status: free inside, fixed at the bound it crosses, with that step);
    ``dx_{k+1} = A dx + B du``. Writes ``d`` (minus the law's step at a clamped stage, minus the step
    elsewhere); returns ``(g' du, largest |du_k|, stages whose status changed)``."""
    nn = NX * NX
    SB = SC[2 * nn + NX : 2 * nn + 2 * NX]
    ASB = SC[2 * nn + 2 * NX : 2 * nn + 3 * NX]
    for i in range(NX):
        SB[i] = 0.0
    gd = 0.0
    dmax = 0.0
    changed = 0
    for k in range(u.shape[0]):
        law = KG[k, NX]
        for i in range(NX):
            law += KG[k, i] * SB[i]
        if u[k] + law > umax:
            du = umax - u[k]
            status = 1.0
        elif u[k] + law < umin:
            du = umin - u[k]
            status = -1.0
        else:
            du = law
            status = 0.0
        if status != KG[k, NX + 1]:
            changed += 1
        KG[k, NX + 1] = status
        KG[k, NX + 2] = du
        d[k] = -law if status != 0.0 else -du
        gd += g[k] * du
        dmax = max(dmax, abs(du))
        for i in range(NX):
            t = GM[k, nn + i] * du
            for j in range(NX):
                t += GM[k, NX * i + j] * SB[j]
            ASB[i] = t
        for i in range(NX):
            SB[i] = ASB[i]
    return gd, dmax, changed


@numba.njit(cache=True)
def _armijo_search(
    x0, u, g, d, ut, J, last, trials, rounding, xdes, udes, p, Q, P, R, wf, dt, umin, umax, X, Xt, J1, J2, opt
):
    """Backtracking (steps 1, 1/2, 1/4, ..., at most ``trials``) along the projection arc ``clip(u - alpha d)``
    with Armijo's condition on the projected change; with ``rounding`` (the predicted decrease is below the
    rounding of J, where comparing costs tells nothing) the full step is also taken unless J rose beyond
    rounding. The accepted point replaces ``u`` and its trajectory ``X`` (with its Jacobians unless ``last``).
    Returns ``(J, step, forward simulations)``, step 0: none accepted (``u``, ``X`` unchanged)."""
    sigma = opt[O_NT_SIGMA]
    alpha = 1.0
    nfwd = 0
    for _ in range(trials):
        project_step(u, d, alpha, umin, umax, ut)
        lin = 0.0
        for k in range(u.shape[0]):
            lin += g[k] * (ut[k] - u[k])
        # a trial of the last iteration needs only J; otherwise its Jacobians too, for the next iteration (the
        # current point's are no longer needed once the step is known: restored by the caller if none is taken)
        if last:
            Jn = forward_cost(x0, ut, xdes, udes, p, Q, P, R, wf, dt, Xt)
        else:
            Jn = forward_jac(x0, ut, xdes, udes, p, Q, P, R, wf, dt, Xt, J1, J2)
        nfwd += 1
        if (Jn <= J + sigma * lin and Jn < J) or (rounding and Jn <= J + 1e-14 * abs(J)):
            _copy(ut, u)
            _copy_states(Xt, X)
            return Jn, alpha, nfwd
        alpha *= 0.5
    return J, 0.0, nfwd


@numba.njit(cache=True)
def _newton_step(x0, u, g, d, ut, J, last, xdes, udes, p, Q, P, R, wf, dt, umin, umax, X, Xt, J1, J2, GM, KG, SC, opt):
    """One projected Gauss-Newton iteration on ``u`` in place (``X``, ``J1``, ``J2``: the model at ``u``;
    ``g``: the gradient there): the box-constrained Gauss-Newton step (:func:`_riccati_direction`), then a
    backtracking line search on the true cost along its projection arc (:func:`_armijo_search`): the cost never
    rises beyond the rounding of J. Where the step is no descent direction (its active set did not settle) or
    its search finds no decrease, the Gauss-Newton Cauchy step along the gradient is searched instead, which
    always descends for a short enough step. Returns ``(J, step, forward simulations, stop)``, ``stop``: 0 go
    on; ``NT_SMALL`` (real-time mode) the step moves no input by more than ``opt[O_NT_DUTOL]``, or the exact
    box-constrained step predicts no decrease: converged; ``NT_NO_DECREASE`` neither step decreased J."""
    _heun_jacobians(J1, J2, dt, GM)
    gd, dmax, exact = _riccati_direction(u, g, xdes, udes, Q, P, R, wf, dt, umin, umax, X, GM, KG, SC, d)
    realtime = opt[O_TOL] <= 0.0
    trials = int(opt[O_NT_TRIALS]) if realtime else 30  # real time: bounded; offline: thorough
    descent = gd < -1e-16 * abs(J)
    if exact and (not descent or (realtime and dmax <= opt[O_NT_DUTOL])):
        return J, 0.0, 0, NT_SMALL
    nfwd = 0
    if descent:
        # near the optimum the predicted decrease falls below the rounding of J: the full step of the
        # (accurate) quadratic model is then taken unless J rose beyond rounding
        Jn, alpha, nfwd = _armijo_search(
            x0,
            u,
            g,
            d,
            ut,
            J,
            last,
            trials,
            gd > -1e-10 * abs(J),
            xdes,
            udes,
            p,
            Q,
            P,
            R,
            wf,
            dt,
            umin,
            umax,
            X,
            Xt,
            J1,
            J2,
            opt,
        )
        if alpha > 0.0:
            return Jn, alpha, nfwd, 0
    # the Gauss-Newton Cauchy step along the gradient (per unit time, GRAMPC's scaling)
    inv_dt = 1.0 / dt
    for k in range(u.shape[0]):
        d[k] = g[k] * inv_dt
    c = _cauchy_step(u, d, Q, P, R, dt, umin, umax, J1, J2, SC)
    if c > 0.0:
        for k in range(u.shape[0]):
            d[k] *= c
        Jn, alpha, n = _armijo_search(
            x0, u, g, d, ut, J, last, trials, False, xdes, udes, p, Q, P, R, wf, dt, umin, umax, X, Xt, J1, J2, opt
        )
        nfwd += n
        if alpha > 0.0:
            return Jn, alpha * c, nfwd, 0
    if not last and nfwd > 0:  # no trial taken: the model's Jacobians at u again, for whatever comes next
        forward_jac(x0, u, xdes, udes, p, Q, P, R, wf, dt, X, J1, J2)
        nfwd += 1
    return J, 0.0, nfwd, NT_NO_DECREASE


@numba.njit(cache=True)
def gpm_solve(S, u, xdes, udes, p, Q, P, ws, shift, fresh):
    """Run the gradient iterations on ``u`` in place (``u`` is the warm start).

    ``S`` packs (few arguments keep the call cheap) the initial state ``x0`` (NX), the settings ``opt``
    (O_* indices), the step-size state ``lss`` that persists across control steps (S_* indices) and the
    diagnostics ``diag`` it writes (D_* indices); ``ws`` is the flat workspace (:func:`workspace_size`). Method 0:
    adaptive line search (:func:`_adaptive_step`); method 1: Barzilai-Borwein step (:func:`_bb_step`); method 2:
    projected Gauss-Newton step with a Riccati sweep (:func:`_newton_step`).
    Real-time mode (``opt[O_TOL] <= 0``): exactly ``opt[O_MAXIT]`` iterations (the Newton rule stops early once
    its step finds no decrease at the rounding of J, or changes no input by more than ``opt[O_NT_DUTOL]``:
    converged). Offline mode: until the
    projected gradient norm is at most ``opt[O_TOL]``; there, once the adaptive line search has collapsed
    (near the optimum the cost changes of its trial steps fall below the rounding of J, it sees no decrease,
    shrinks its interval to ``ls_min`` and would stay put), the remaining iterations take Barzilai-Borwein
    steps (:func:`_hand_over`). With ``shift`` the warm start is first shifted by one sample (the previous
    control step's solution). ``fresh``: the problem changed beyond the shift (the BB rule then starts with the
    Cauchy step, where ``opt[O_BB_CAUCHY]`` says so).
    """
    N = u.shape[0]
    x0 = S[S_X0:S_OPT]
    opt = S[S_OPT:S_LSS]
    lss = S[S_LSS:S_DIAG]
    diag = S[S_DIAG:N_S]
    X, Xt, J1, J2, V, GM, KG, SC = workspace_views(ws, N)
    dt = opt[O_DT]
    umin = opt[O_UMIN]
    umax = opt[O_UMAX]
    R = opt[O_R]
    wf = opt[O_WFAT]
    max_iter = int(opt[O_MAXIT])
    tol = opt[O_TOL]
    method = int(opt[O_METHOD])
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
    stopped = 0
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
        if method == 0:
            J, alpha, n, collapsed = _adaptive_step(
                x0, u, d, ut, J, last, xdes, udes, p, Q, P, R, wf, dt, umin, umax, X, Xt, J1, J2, opt, lss
            )
            nfwd += n
            if collapsed and tol > 0.0:
                _hand_over(u, d, up, dp, lss, opt)
                method = 1
        elif method == 2:
            J, alpha, n, stop = _newton_step(
                x0, u, g, d, ut, J, last, xdes, udes, p, Q, P, R, wf, dt, umin, umax, X, Xt, J1, J2, GM, KG, SC, opt
            )
            nfwd += n
            if stop != 0:  # converged, or no decrease found
                if tol <= 0.0:  # real-time mode: the remaining iterations would find nothing new
                    it += 1
                    stopped = stop
                    break
                for k in range(N):  # offline mode: go on with BB steps to reach tol, as the adaptive rule does
                    d[k] = g[k] * inv_dt
                _hand_over(u, d, up, dp, lss, opt)
                method = 1
        else:
            J, alpha = _bb_step(
                x0,
                u,
                d,
                up,
                dp,
                it == 0 and fresh and opt[O_BB_CAUCHY] > 0.0,
                last,
                xdes,
                udes,
                p,
                Q,
                P,
                R,
                wf,
                dt,
                umin,
                umax,
                X,
                J1,
                J2,
                SC,
                opt,
                lss,
            )
            nfwd += 1
        it += 1
    diag[D_J] = J
    diag[D_ITER] = it
    diag[D_GNORM] = gnorm
    diag[D_STEP] = alpha
    diag[D_NFWD] = nfwd
    diag[D_CONV] = converged
    diag[D_STOP] = stopped


@numba.njit(cache=True)
def gradient(x0, u, xdes, udes, p, Q, P, R, wf, dt, X, J1, J2, g_out):
    """J and its exact gradient dJ/du (not scaled) at ``u``; for checks and offline use."""
    J = forward_jac(x0, u, xdes, udes, p, Q, P, R, wf, dt, X, J1, J2)
    backward_gradient(u, xdes, udes, Q, P, R, wf, dt, X, J1, J2, g_out)
    return J
