"""numba kernels of the first-order step rules of the gradient-projection solver (the ``control/_gpm_*`` family).

GRAMPC's adaptive line search (three trial steps along the gradient, a quadratic fit, the interval adapted
across iterations and control steps) and the Barzilai-Borwein step (its first iteration after a change of the
problem the Gauss-Newton Cauchy step, :func:`fesmpc.control._gpm_common.cauchy_step`), and the hand-over from a
collapsed line search to Barzilai-Borwein steps in offline mode. Each updates the inputs in place and returns
the new cost; :func:`fesmpc.control._gpm_kernels.gpm_solve` calls them. Bound to the stages of either problem
(the imports below, swapped by :func:`fesmpc.control.gpm.solver_kernels`).
"""

import numba
import numpy as np

from fesmpc.control._gpm_common import cauchy_step, copy_states, copy_to, project_step
from fesmpc.control._gpm_layout import (
    O_BB_MAX,
    O_BB_MIN,
    O_LS_ADAPT,
    O_LS_INIT,
    O_LS_IVL,
    O_LS_MAX,
    O_LS_MIN,
    O_LS_TOL,
    S_BB,
    S_FIT,
    S_HI,
    S_LO,
    S_MID,
)
from fesmpc.control._gpm_stages3 import forward_cost, forward_cost3, forward_jac

__all__ = ["fit_quadratic", "adaptive_step", "bb_step", "hand_over"]


@numba.njit(cache=True)
def fit_quadratic(a0: float, a1: float, a2: float, J0: float, J1: float, J2: float) -> float:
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
def _adapt_interval(lss: np.ndarray, opt: np.ndarray) -> None:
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
def adaptive_step(
    x0: np.ndarray,
    u: np.ndarray,
    d: np.ndarray,
    ut: np.ndarray,
    J: float,
    last: bool,
    xdes: np.ndarray,
    udes: np.ndarray,
    p: np.ndarray,
    Q: np.ndarray,
    P: np.ndarray,
    R: float,
    wf: float,
    dt: float,
    umin: float,
    umax: float,
    X: np.ndarray,
    Xt: np.ndarray,
    J1: np.ndarray,
    J2: np.ndarray,
    opt: np.ndarray,
    lss: np.ndarray,
) -> tuple[float, float, int, bool]:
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
        copy_to(ut, u)
        copy_states(Xt, X)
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
def bb_step(
    x0: np.ndarray,
    u: np.ndarray,
    d: np.ndarray,
    up: np.ndarray,
    dp: np.ndarray,
    first: bool,
    last: bool,
    xdes: np.ndarray,
    udes: np.ndarray,
    p: np.ndarray,
    Q: np.ndarray,
    P: np.ndarray,
    R: float,
    wf: float,
    dt: float,
    umin: float,
    umax: float,
    X: np.ndarray,
    J1: np.ndarray,
    J2: np.ndarray,
    SC: np.ndarray,
    opt: np.ndarray,
    lss: np.ndarray,
) -> tuple[float, float]:
    """One Barzilai-Borwein step (BB2: s'y / y'y, from the previous iterate ``up`` and direction ``dp``) on
    ``u`` in place; without a usable pair the last step ``lss[S_BB]``. With ``first`` (the first iteration
    after a change of the problem) the Gauss-Newton Cauchy step instead
    (:func:`fesmpc.control._gpm_common.cauchy_step`): the pair
    would span two different problems, and the BB2 quotient of such a pair is no curvature of either (it
    collapses to tiny steps that the later pairs keep). Returns ``(J, step)``."""
    N = u.shape[0]
    a = lss[S_BB]
    if first:
        c = cauchy_step(u, d, Q, P, R, dt, umin, umax, J1, J2, SC)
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
    copy_to(u, up)
    copy_to(d, dp)
    project_step(u, d, a, umin, umax, u)
    if last:
        return forward_cost(x0, u, xdes, udes, p, Q, P, R, wf, dt, X), a
    return forward_jac(x0, u, xdes, udes, p, Q, P, R, wf, dt, X, J1, J2), a


@numba.njit(cache=True)
def hand_over(u: np.ndarray, d: np.ndarray, up: np.ndarray, dp: np.ndarray, lss: np.ndarray, opt: np.ndarray) -> None:
    """Offline mode, the adaptive line search collapsed: go on with Barzilai-Borwein steps, which need no cost
    comparisons (the pair ``up, dp = u, d`` makes the first one ``lss[S_BB]``), and restart the interval for the
    next solve."""
    copy_to(u, up)
    copy_to(d, dp)
    mid = opt[O_LS_INIT]
    lss[S_LO] = mid * (1 - opt[O_LS_IVL])
    lss[S_MID] = mid
    lss[S_HI] = mid * (1 + opt[O_LS_IVL])
    lss[S_FIT] = mid
