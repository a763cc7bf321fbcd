"""numba kernels of the hybrid solver's Newton step rule (the ``control/_hgpm_*`` family).

The one-input rule (:mod:`fesmpc.control._gpm_newton`) for any number of inputs: the box-constrained
Gauss-Newton step by a primal-dual active set per input and stage, each guess solved by a Riccati sweep, then
a backtracking line search with Armijo's condition along the projection arc, and where that finds no decrease
the Gauss-Newton Cauchy step along the gradient. Per stage the Q-function of the step ``du`` is
``du' H du + 2 du' (h + G dx)`` (``H = dt diag(R) + B' S B``, ``h = rho + B' s``, ``G = B' S A``, the cost's
exact weights and the Heun map's Jacobians): the free inputs take the minimiser given the fixed ones' steps
(a small Cholesky solve, no allocation), the fixed ones their step to the bound. The value function then
updates as ``S <- A' S A + G_f' K_f + W``, ``s <- A' s + G' kappa + W e``.
"""

import math

import numba
import numpy as np

from fesmpc.control._gpm_layout import NT_NO_DECREASE, NT_SMALL, O_NT_DUTOL, O_NT_SIGMA, O_NT_TRIALS, O_TOL
from fesmpc.control._hgpm_stages import NX, forward_cost, forward_jac
from fesmpc.control._hgpm_steps import _blocked, cauchy_step, copy2, project

__all__ = ["newton_step", "N_PASSES"]

#: The most Riccati sweeps per iteration (one per guess of the active set).
N_PASSES = 6
# rows of the per-stage vectors VV (N, 4, NU)
_KAPPA, _H, _STATUS, _FIXED = 0, 1, 2, 3


@numba.njit(cache=True)
def _cholesky_solve(M: np.ndarray, n: int, RHS: np.ndarray, ncols: int) -> bool:
    """Solve ``M[:n, :n] X = RHS[:n, :ncols]`` in place (``RHS`` becomes ``X``, ``M`` its Cholesky factor);
    False if ``M`` is not positive definite."""
    for j in range(n):
        s = M[j, j]
        for m in range(j):
            s -= M[j, m] * M[j, m]
        if s <= 0.0:
            return False
        M[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            t = M[i, j]
            for m in range(j):
                t -= M[i, m] * M[j, m]
            M[i, j] = t / M[j, j]
    for c in range(ncols):
        for i in range(n):
            t = RHS[i, c]
            for m in range(i):
                t -= M[i, m] * RHS[m, c]
            RHS[i, c] = t / M[i, i]
        for i in range(n - 1, -1, -1):
            t = RHS[i, c]
            for m in range(i + 1, n):
                t -= M[m, i] * RHS[m, c]
            RHS[i, c] = t / M[i, i]
    return True


@numba.njit(cache=True)
def _stage_law(k: int, nu: int, KK: np.ndarray, GG: np.ndarray, HH: np.ndarray, VV: np.ndarray, NH: np.ndarray) -> bool:
    """Stage ``k``'s law ``kappa + K dx`` (into ``VV[k, _KAPPA]``, ``KK[k]``) from its ``H, h, G`` and status."""
    nf = 0
    for a in range(nu):
        if VV[k, _STATUS, a] == 0.0:
            NH[nf, nu + NX + 2] = a
            nf += 1
        else:
            VV[k, _KAPPA, a] = VV[k, _FIXED, a]
            for j in range(NX):
                KK[k, a, j] = 0.0
    if nf == 0:
        return True
    for p in range(nf):
        ia = int(NH[p, nu + NX + 2])
        for q in range(nf):
            NH[p, q] = HH[k, ia, int(NH[q, nu + NX + 2])]
        r = VV[k, _H, ia]
        for b in range(nu):
            if VV[k, _STATUS, b] != 0.0:
                r += HH[k, ia, b] * VV[k, _FIXED, b]
        NH[p, nu] = -r
        for j in range(NX):
            NH[p, nu + 1 + j] = -GG[k, ia, j]
    ok = _cholesky_solve(NH[:, :nu], nf, NH[:, nu : nu + NX + 1], NX + 1)
    for p in range(nf):
        ia = int(NH[p, nu + NX + 2])
        VV[k, _KAPPA, ia] = NH[p, nu]
        for j in range(NX):
            KK[k, ia, j] = NH[p, nu + 1 + j]
    return ok


@numba.njit(cache=True)
def _riccati_backward(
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
    KK: np.ndarray,
    GG: np.ndarray,
    HH: np.ndarray,
    VV: np.ndarray,
    NM: np.ndarray,
    NB: np.ndarray,
    NV: np.ndarray,
    NH: np.ndarray,
) -> bool:
    """The backward sweep: every stage's ``H``, ``h``, ``G`` and law given the status of its inputs; False if a
    stage's reduced Hessian was not positive definite."""
    N, nu = U.shape[0], U.shape[1]
    h2 = 0.5 * dt
    S, AS, s, t = NM[0], NM[1], NV[0], NV[1]
    ok = True
    for i in range(NX):
        s[i] = 0.0
        for j in range(NX):
            S[i, j] = 0.0
    for i in range(3):
        e = 0.0
        for j in range(3):
            w = h2 * Q[i, j] + P[i, j]
            S[i, j] = w
            e += w * (X[N, j] - xdes[N, j])
        s[i] = e
    s[3] = -0.5 * wf
    for k in range(N - 1, -1, -1):
        for i in range(NX):
            for b in range(nu):
                v = 0.0
                for m in range(NX):
                    v += S[i, m] * GB[k, m, b]
                NB[i, b] = v
        for a in range(nu):
            for b in range(nu):
                v = dt * R[a] if a == b else 0.0
                for i in range(NX):
                    v += GB[k, i, a] * NB[i, b]
                HH[k, a, b] = v
            v = h2 * R[a] * (2.0 * U[k, a] - udes[k, a] - udes[k + 1, a])
            for i in range(NX):
                v += GB[k, i, a] * s[i]
            VV[k, _H, a] = v
            for j in range(NX):
                v = 0.0
                for i in range(NX):
                    v += NB[i, a] * GA[k, i, j]
                GG[k, a, j] = v
        ok = _stage_law(k, nu, KK, GG, HH, VV, NH) and ok
        if k == 0:
            break
        for i in range(NX):
            v = 0.0
            for m in range(NX):
                v += GA[k, m, i] * s[m]
            for a in range(nu):
                v += GG[k, a, i] * VV[k, _KAPPA, a]
            t[i] = v
            for j in range(NX):
                v = 0.0
                for m in range(NX):
                    v += GA[k, m, i] * S[m, j]
                AS[i, j] = v
        for i in range(NX):
            for j in range(NX):
                v = 0.0
                for m in range(NX):
                    v += AS[i, m] * GA[k, m, j]
                for a in range(nu):
                    if VV[k, _STATUS, a] == 0.0:
                        v += GG[k, a, i] * KK[k, a, j]
                S[i, j] = v
            s[i] = t[i]
        for i in range(3):
            e = 0.0
            for j in range(3):
                w = dt * Q[i, j]
                S[i, j] += w
                e += w * (X[k, j] - xdes[k, j])
            s[i] += e
    return ok


@numba.njit(cache=True)
def _riccati_forward(
    U: np.ndarray,
    G: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    GA: np.ndarray,
    GB: np.ndarray,
    KK: np.ndarray,
    GG: np.ndarray,
    HH: np.ndarray,
    VV: np.ndarray,
    NV: np.ndarray,
    NH: np.ndarray,
    D: np.ndarray,
) -> tuple[float, float, int]:
    """The forward pass: each stage's law from the state deviation it reaches, clipped to the box (a free input
    whose law leaves the box is fixed at that bound; a fixed one whose multiplier points back into the box is
    released). Writes ``D`` (minus the law's step of an input clamped now, so that shorter trials follow the
    projection arc; minus the step elsewhere); returns ``(G' du, largest |du|, inputs whose status changed)``."""
    nu = U.shape[1]
    dx, nxt = NV[2], NV[3]
    col = nu + NX + 1
    for i in range(NX):
        dx[i] = 0.0
    gd = 0.0
    dmax = 0.0
    changed = 0
    for k in range(U.shape[0]):
        for a in range(nu):
            law = VV[k, _KAPPA, a]
            if VV[k, _STATUS, a] == 0.0:
                for j in range(NX):
                    law += KK[k, a, j] * dx[j]
            NH[a, col] = law
        for a in range(nu):
            law = NH[a, col]
            old = VV[k, _STATUS, a]
            status = old
            du = law
            if old == 0.0:
                if U[k, a] + law > hi[a]:
                    du, status = hi[a] - U[k, a], 1.0
                elif U[k, a] + law < lo[a]:
                    du, status = lo[a] - U[k, a], -1.0
            else:
                lam = VV[k, _H, a]
                for b in range(nu):
                    lam += HH[k, a, b] * NH[b, col]
                for j in range(NX):
                    lam += GG[k, a, j] * dx[j]
                if (old < 0.0 and lam < 0.0) or (old > 0.0 and lam > 0.0):
                    status = 0.0
            if status != old:
                changed += 1
            VV[k, _STATUS, a] = status
            VV[k, _FIXED, a] = du
            D[k, a] = -law if (status != 0.0 and old == 0.0) else -du
            gd += G[k, a] * du
            dmax = max(dmax, abs(du))
            NH[a, col] = du
        for i in range(NX):
            v = 0.0
            for j in range(NX):
                v += GA[k, i, j] * dx[j]
            for a in range(nu):
                v += GB[k, i, a] * NH[a, col]
            nxt[i] = v
        for i in range(NX):
            dx[i] = nxt[i]
    return gd, dmax, changed


@numba.njit(cache=True)
def _armijo_search(
    x0: np.ndarray,
    U: np.ndarray,
    G: np.ndarray,
    D: np.ndarray,
    Ut: np.ndarray,
    J: float,
    last: bool,
    trials: int,
    rounding: bool,
    xdes: np.ndarray,
    udes: np.ndarray,
    p: np.ndarray,
    Q: np.ndarray,
    P: np.ndarray,
    R: np.ndarray,
    wf: float,
    dt: float,
    scale: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    X: np.ndarray,
    Xt: np.ndarray,
    SX: np.ndarray,
    SA: np.ndarray,
    SB: np.ndarray,
    GA: np.ndarray,
    GB: np.ndarray,
    opt: np.ndarray,
) -> tuple[float, float, int]:
    """Backtracking along ``clip(U - alpha D)`` with Armijo's condition (as the one-input rule's). Returns
    ``(J, step, forward simulations)``, step 0: none accepted (``U``, ``X`` unchanged)."""
    sigma = opt[O_NT_SIGMA]
    alpha = 1.0
    nfwd = 0
    for _ in range(trials):
        project(U, D, alpha, lo, hi, Ut)
        lin = 0.0
        for k in range(U.shape[0]):
            for a in range(U.shape[1]):
                lin += G[k, a] * (Ut[k, a] - U[k, a])
        if last:
            Jn = forward_cost(x0, Ut, xdes, udes, p, Q, P, R, wf, dt, scale, Xt, SX)
        else:
            Jn = forward_jac(x0, Ut, xdes, udes, p, Q, P, R, wf, dt, scale, Xt, SX, SA, SB, GA, GB)
        nfwd += 1
        if (Jn <= J + sigma * lin and Jn < J) or (rounding and Jn <= J + 1e-14 * abs(J)):
            copy2(Ut, U)
            copy2(Xt, X)
            return Jn, alpha, nfwd
        alpha *= 0.5
    return J, 0.0, nfwd


@numba.njit(cache=True)
def newton_step(
    x0: np.ndarray,
    U: np.ndarray,
    G: np.ndarray,
    D: np.ndarray,
    Ut: np.ndarray,
    J: float,
    last: bool,
    xdes: np.ndarray,
    udes: np.ndarray,
    p: np.ndarray,
    Q: np.ndarray,
    P: np.ndarray,
    R: np.ndarray,
    wf: float,
    dt: float,
    scale: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    X: np.ndarray,
    Xt: np.ndarray,
    SX: np.ndarray,
    SA: np.ndarray,
    SB: np.ndarray,
    GA: np.ndarray,
    GB: np.ndarray,
    KK: np.ndarray,
    GG: np.ndarray,
    HH: np.ndarray,
    VV: np.ndarray,
    NM: np.ndarray,
    NB: np.ndarray,
    NV: np.ndarray,
    NH: np.ndarray,
    opt: np.ndarray,
) -> tuple[float, float, int, int]:
    """One projected Gauss-Newton iteration on ``U`` in place; returns ``(J, step, forward simulations, stop)``
    with the one-input rule's meaning of ``stop`` (``NT_SMALL``: converged, ``NT_NO_DECREASE``)."""
    N, nu = U.shape[0], U.shape[1]
    for k in range(N):
        for a in range(nu):
            if _blocked(U[k, a], G[k, a], lo[a], hi[a]):
                VV[k, _STATUS, a] = -1.0 if G[k, a] > 0.0 else 1.0
            else:
                VV[k, _STATUS, a] = 0.0
            VV[k, _FIXED, a] = 0.0
    gd, dmax, changed, pd = 0.0, 0.0, 1, True
    for _ in range(N_PASSES):
        pd = _riccati_backward(U, xdes, udes, Q, P, R, wf, dt, X, GA, GB, KK, GG, HH, VV, NM, NB, NV, NH)
        gd, dmax, changed = _riccati_forward(U, G, lo, hi, GA, GB, KK, GG, HH, VV, NV, NH, D)
        if changed == 0 or not pd:
            break
    exact = changed == 0 and pd
    realtime = opt[O_TOL] <= 0.0
    trials = int(opt[O_NT_TRIALS]) if realtime else 30
    descent = pd and gd < -1e-16 * abs(J)
    if exact and (not descent or (realtime and dmax <= opt[O_NT_DUTOL])):
        return J, 0.0, 0, NT_SMALL
    nfwd = 0
    if descent:
        rounding = gd > -1e-10 * abs(J)
        Jn, alpha, nfwd = _armijo_search(
            x0, U, G, D, Ut, J, last, trials, rounding, xdes, udes, p, Q, P, R, wf, dt, scale, lo, hi, X, Xt, SX, SA,
            SB, GA, GB, opt,
        )  # fmt: skip
        if alpha > 0.0:
            return Jn, alpha, nfwd, 0
    inv_dt = 1.0 / dt
    for k in range(N):
        for a in range(nu):
            D[k, a] = G[k, a] * inv_dt
    c = cauchy_step(U, D, Q, P, R, dt, lo, hi, GA, GB, SX)
    if c > 0.0:
        for k in range(N):
            for a in range(nu):
                D[k, a] *= c
        Jn, alpha, n = _armijo_search(
            x0, U, G, D, Ut, J, last, trials, False, xdes, udes, p, Q, P, R, wf, dt, scale, lo, hi, X, Xt, SX, SA, SB,
            GA, GB, opt,
        )  # fmt: skip
        nfwd += n
        if alpha > 0.0:
            return Jn, alpha * c, nfwd, 0
    if not last and nfwd > 0:
        forward_jac(x0, U, xdes, udes, p, Q, P, R, wf, dt, scale, X, SX, SA, SB, GA, GB)
        nfwd += 1
    return J, 0.0, nfwd, NT_NO_DECREASE
