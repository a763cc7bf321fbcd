"""numba kernels of the hybrid solver's first-order step rules (the ``control/_hgpm_*`` family).

The same rules as the one-input solver's (:mod:`fesmpc.control._gpm_first_order`), on inputs ``U`` (N, NU)
within a box per input (``lo[j] <= U[k, j] <= hi[j]``, the projection onto the product of the boxes): GRAMPC's
adaptive line search (three trial steps, a quadratic fit, the interval adapted across iterations and control
steps), the Barzilai-Borwein step (after a change of the problem the Gauss-Newton Cauchy step), and the
hand-over from a collapsed line search to Barzilai-Borwein steps in offline mode; and the kernels they share
with the Newton rule (projection, projected gradient norm, copies, shift, the Cauchy step). The stages come
from :mod:`fesmpc.control._hgpm_stages`.
"""

import math

import numba
import numpy as np

from fesmpc.control._gpm_first_order import _adapt_interval, fit_quadratic  # model-free: shared
from fesmpc.control._gpm_layout import (
    O_BB_MAX,
    O_BB_MIN,
    O_LS_ADAPT,
    O_LS_INIT,
    O_LS_IVL,
    O_LS_MIN,
    S_BB,
    S_FIT,
    S_HI,
    S_LO,
    S_MID,
)
from fesmpc.control._hgpm_stages import NX, forward_cost, forward_jac

__all__ = [
    "project",
    "projected_gradient_norm",
    "shift_by_one",
    "copy2",
    "cauchy_step",
    "adaptive_step",
    "bb_step",
    "hand_over",
]


@numba.njit(cache=True)
def project(U: np.ndarray, D: np.ndarray, alpha: float, lo: np.ndarray, hi: np.ndarray, out: np.ndarray) -> None:
    """``out = clip(U - alpha D)`` onto the box of each input."""
    for k in range(U.shape[0]):
        for j in range(U.shape[1]):
            v = U[k, j] - alpha * D[k, j]
            if v < lo[j]:
                v = lo[j]
            elif v > hi[j]:
                v = hi[j]
            out[k, j] = v


@numba.njit(cache=True, inline="always")
def _blocked(u: float, g: float, lo: float, hi: float) -> bool:
    """A gradient component that an active bound blocks (a step along ``-g`` would leave the box)."""
    return (u <= lo and g > 0.0) or (u >= hi and g < 0.0)


@numba.njit(cache=True)
def projected_gradient_norm(U: np.ndarray, G: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Euclidean norm of the gradient components not blocked by an active bound."""
    s = 0.0
    for k in range(U.shape[0]):
        for j in range(U.shape[1]):
            if not _blocked(U[k, j], G[k, j], lo[j], hi[j]):
                s += G[k, j] * G[k, j]
    return math.sqrt(s)


@numba.njit(cache=True)
def shift_by_one(V: np.ndarray) -> None:
    """Shift the rows of ``V`` one stage towards its start in place, the last row held."""
    for k in range(V.shape[0] - 1):
        for j in range(V.shape[1]):
            V[k, j] = V[k + 1, j]


@numba.njit(cache=True)
def copy2(src: np.ndarray, dst: np.ndarray) -> None:
    """``dst[:] = src`` for matrices, without a temporary."""
    for k in range(src.shape[0]):
        for j in range(src.shape[1]):
            dst[k, j] = src[k, j]


@numba.njit(cache=True)
def cauchy_step(
    U: np.ndarray,
    D: np.ndarray,
    Q: np.ndarray,
    P: np.ndarray,
    R: np.ndarray,
    dt: float,
    lo: np.ndarray,
    hi: np.ndarray,
    GA: np.ndarray,
    GB: np.ndarray,
    SX: np.ndarray,
) -> float:
    """The step along ``-D`` that minimises the Gauss-Newton model of the cost, ``G'D_f / (D_f' H D_f)`` (``D_f``
    the components of ``D`` not blocked by a bound, ``G = dt D``), ``H D_f`` from one pass of the linearised
    Heun map; 0 where the curvature is not positive. ``SX``: scratch (>= 3, NX)."""
    N, nu = U.shape[0], U.shape[1]
    h2 = 0.5 * dt
    dx, nxt = SX[0], SX[1]
    for i in range(NX):
        dx[i] = 0.0
    gd = 0.0
    curv = 0.0
    for k in range(N):
        for i in range(NX):
            t = 0.0
            for m in range(NX):
                t += GA[k, i, m] * dx[m]
            nxt[i] = t
        for j in range(nu):
            dk = 0.0 if _blocked(U[k, j], D[k, j], lo[j], hi[j]) else D[k, j]
            gd += dt * dk * dk
            curv += 2.0 * dt * R[j] * dk * dk
            for i in range(NX):
                nxt[i] += GB[k, i, j] * dk
        for i in range(NX):
            dx[i] = nxt[i]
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
def adaptive_step(
    x0: np.ndarray,
    U: np.ndarray,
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
    opt: np.ndarray,
    lss: np.ndarray,
) -> tuple[float, float, int, bool]:
    """One iteration of the adaptive line search on ``U`` (in place) along ``D``, from cost ``J``: never a cost
    increase. Returns ``(J, step, forward simulations, collapsed)`` as the one-input rule does."""
    _adapt_interval(lss, opt)
    a0, a1, a2 = lss[S_LO], lss[S_MID], lss[S_HI]
    project(U, D, a0, lo, hi, Ut)
    J0 = forward_cost(x0, Ut, xdes, udes, p, Q, P, R, wf, dt, scale, Xt, SX)
    project(U, D, a1, lo, hi, Ut)
    J1 = forward_cost(x0, Ut, xdes, udes, p, Q, P, R, wf, dt, scale, Xt, SX)
    project(U, D, a2, lo, hi, Ut)
    J2 = forward_cost(x0, Ut, xdes, udes, p, Q, P, R, wf, dt, scale, Xt, SX)
    best_a, best_J = 0.0, J
    if J0 < best_J:
        best_a, best_J = a0, J0
    if J1 < best_J:
        best_a, best_J = a1, J1
    if J2 < best_J:
        best_a, best_J = a2, J2
    nfwd = 4
    a_fit = fit_quadratic(a0, a1, a2, J0, J1, J2)
    lss[S_FIT] = a_fit
    project(U, D, a_fit, lo, hi, Ut)
    if last:
        Jn = forward_cost(x0, Ut, xdes, udes, p, Q, P, R, wf, dt, scale, Xt, SX)
    else:
        Jn = forward_jac(x0, Ut, xdes, udes, p, Q, P, R, wf, dt, scale, Xt, SX, SA, SB, GA, GB)
    if Jn <= best_J:
        copy2(Ut, U)
        copy2(Xt, X)
        return Jn, a_fit, nfwd, False
    if best_a > 0.0:
        project(U, D, best_a, lo, hi, U)
    if best_a > 0.0 or not last:
        if last:
            J = forward_cost(x0, U, xdes, udes, p, Q, P, R, wf, dt, scale, X, SX)
        else:
            J = forward_jac(x0, U, xdes, udes, p, Q, P, R, wf, dt, scale, X, SX, SA, SB, GA, GB)
        nfwd += 1
    if best_a == 0.0:
        lss[S_FIT] = lss[S_LO]
    return J, best_a, nfwd, best_a == 0.0 and lss[S_LO] / opt[O_LS_ADAPT] < opt[O_LS_MIN]


@numba.njit(cache=True)
def bb_step(
    x0: np.ndarray,
    U: np.ndarray,
    D: np.ndarray,
    Up: np.ndarray,
    Dp: np.ndarray,
    first: bool,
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
    SX: np.ndarray,
    SA: np.ndarray,
    SB: np.ndarray,
    GA: np.ndarray,
    GB: np.ndarray,
    opt: np.ndarray,
    lss: np.ndarray,
) -> tuple[float, float]:
    """One Barzilai-Borwein step (BB2 from the pair ``Up``, ``Dp``; with ``first`` the Gauss-Newton Cauchy
    step) on ``U`` in place. Returns ``(J, step)``."""
    step = lss[S_BB]
    if first:
        c = cauchy_step(U, D, Q, P, R, dt, lo, hi, GA, GB, SX)
        if c > 0.0:
            step = c
    else:
        sy = 0.0
        yy = 0.0
        for k in range(U.shape[0]):
            for j in range(U.shape[1]):
                sk = U[k, j] - Up[k, j]
                yk = D[k, j] - Dp[k, j]
                sy += sk * yk
                yy += yk * yk
        if sy > 0.0 and yy > 0.0:
            step = sy / yy
    step = min(max(step, opt[O_BB_MIN]), opt[O_BB_MAX])
    lss[S_BB] = step
    copy2(U, Up)
    copy2(D, Dp)
    project(U, D, step, lo, hi, U)
    if last:
        return forward_cost(x0, U, xdes, udes, p, Q, P, R, wf, dt, scale, X, SX), step
    return forward_jac(x0, U, xdes, udes, p, Q, P, R, wf, dt, scale, X, SX, SA, SB, GA, GB), step


@numba.njit(cache=True)
def hand_over(U: np.ndarray, D: np.ndarray, Up: np.ndarray, Dp: np.ndarray, lss: np.ndarray, opt: np.ndarray) -> None:
    """Offline mode, the adaptive line search collapsed: go on with Barzilai-Borwein steps and restart the
    interval for the next solve."""
    copy2(U, Up)
    copy2(D, Dp)
    mid = opt[O_LS_INIT]
    lss[S_LO] = mid * (1 - opt[O_LS_IVL])
    lss[S_MID] = mid
    lss[S_HI] = mid * (1 + opt[O_LS_IVL])
    lss[S_FIT] = mid
