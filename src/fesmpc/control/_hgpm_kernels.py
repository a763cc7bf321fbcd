"""numba kernels of the hybrid gradient-projection solver (the ``control/_hgpm_*`` family): the solve.

The iterations' loop of the one-input solver (:func:`fesmpc.control._gpm_kernels.gpm_solve`: warm start and
shift, gradient, one iteration of the step rule, the diagnostics) on inputs ``U`` (N, NU), with the flat
workspace's layout. The stages are :mod:`fesmpc.control._hgpm_stages`, the first-order rules
:mod:`fesmpc.control._hgpm_steps`, the Newton rule :mod:`fesmpc.control._hgpm_newton`; the settings, the
step-size state and the diagnostics use the indices of :mod:`fesmpc.control._gpm_layout` (its ``O_UMIN``,
``O_UMAX`` and ``O_R`` unused: the bounds and weights are vectors, one entry per input).
"""

import numba
import numpy as np

from fesmpc.control._gpm_layout import (
    D_CONV,
    D_GNORM,
    D_ITER,
    D_J,
    D_J0,
    D_NFWD,
    D_STEP,
    D_STOP,
    O_BB_CAUCHY,
    O_DT,
    O_MAXIT,
    O_METHOD,
    O_TOL,
    O_WFAT,
)
from fesmpc.control._hgpm_newton import newton_step
from fesmpc.control._hgpm_stages import NX, backward_gradient, forward_jac, simulate
from fesmpc.control._hgpm_steps import adaptive_step, bb_step, hand_over, project, projected_gradient_norm, shift_by_one

__all__ = ["workspace_size", "workspace_views", "hgpm_solve", "gradient", "simulate", "NX"]


def _sizes(N: int, nu: int) -> tuple[tuple[int, ...], ...]:
    """The shapes of the workspace's arrays, in order."""
    return (
        (2, N + 1, NX),  # X, Xt: trajectory at the iterate and at a trial
        (5, N, nu),  # G, D, Ut, Up, Dp: gradient, direction, trial, the Barzilai-Borwein pair
        (N, NX, NX),  # GA: the Heun map's state Jacobian per stage
        (N, NX, nu),  # GB: its input Jacobian
        (4, NX),  # SX: vector scratch
        (2, NX, NX),  # SA: the model's state Jacobians at the two Heun points
        (2, NX, nu),  # SB: its input Jacobians
        (N, nu, NX),  # KK: the Newton rule's feedback gains
        (N, nu, NX),  # GG: B' S A per stage
        (N, nu, nu),  # HH: the Q-function's Hessian per stage
        (N, 4, nu),  # VV: kappa, h, status, fixed step per stage
        (2, NX, NX),  # NM: S, A' S
        (NX, nu),  # NB: S B
        (4, NX),  # NV: s, scratch, dx, scratch
        (nu, nu + NX + 3),  # NH: reduced Hessian | right-hand sides | step | free indices
    )


def workspace_size(N: int, nu: int) -> int:
    """Length of the flat workspace of :func:`hgpm_solve` for horizon ``N`` and ``nu`` inputs."""
    return sum(int(np.prod(s)) for s in _sizes(N, nu))


@numba.njit(cache=True)
def workspace_views(ws: np.ndarray, N: int, nu: int) -> tuple[np.ndarray, ...]:
    """The arrays of the flat workspace (shapes as ``_sizes``), views into ``ws``."""
    o = 0
    XX = ws[o : o + 2 * (N + 1) * NX].reshape((2, N + 1, NX))
    o += 2 * (N + 1) * NX
    V = ws[o : o + 5 * N * nu].reshape((5, N, nu))
    o += 5 * N * nu
    GA = ws[o : o + N * NX * NX].reshape((N, NX, NX))
    o += N * NX * NX
    GB = ws[o : o + N * NX * nu].reshape((N, NX, nu))
    o += N * NX * nu
    SX = ws[o : o + 4 * NX].reshape((4, NX))
    o += 4 * NX
    SA = ws[o : o + 2 * NX * NX].reshape((2, NX, NX))
    o += 2 * NX * NX
    SB = ws[o : o + 2 * NX * nu].reshape((2, NX, nu))
    o += 2 * NX * nu
    KK = ws[o : o + N * nu * NX].reshape((N, nu, NX))
    o += N * nu * NX
    GG = ws[o : o + N * nu * NX].reshape((N, nu, NX))
    o += N * nu * NX
    HH = ws[o : o + N * nu * nu].reshape((N, nu, nu))
    o += N * nu * nu
    VV = ws[o : o + N * 4 * nu].reshape((N, 4, nu))
    o += N * 4 * nu
    NM = ws[o : o + 2 * NX * NX].reshape((2, NX, NX))
    o += 2 * NX * NX
    NB = ws[o : o + NX * nu].reshape((NX, nu))
    o += NX * nu
    NV = ws[o : o + 4 * NX].reshape((4, NX))
    o += 4 * NX
    NH = ws[o : o + nu * (nu + NX + 3)].reshape((nu, nu + NX + 3))
    return XX, V, GA, GB, SX, SA, SB, KK, GG, HH, VV, NM, NB, NV, NH


@numba.njit(cache=True)
def hgpm_solve(
    x0: np.ndarray,
    U: np.ndarray,
    xdes: np.ndarray,
    udes: np.ndarray,
    p: np.ndarray,
    Q: np.ndarray,
    P: np.ndarray,
    R: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    scale: np.ndarray,
    opt: np.ndarray,
    lss: np.ndarray,
    diag: np.ndarray,
    ws: np.ndarray,
    shift: bool,
    fresh: bool,
) -> None:
    """Run the gradient iterations on ``U`` (N, NU) in place, as the one-input solver does (the same methods,
    modes, stopping rules and diagnostics; see :func:`fesmpc.control._gpm_kernels.gpm_solve`)."""
    N, nu = U.shape[0], U.shape[1]
    XX, V, GA, GB, SX, SA, SB, KK, GG, HH, VV, NM, NB, NV, NH = workspace_views(ws, N, nu)
    X, Xt = XX[0], XX[1]
    G, D, Ut, Up, Dp = V[0], V[1], V[2], V[3], V[4]
    dt, wf, tol = opt[O_DT], opt[O_WFAT], opt[O_TOL]
    max_iter = int(opt[O_MAXIT])
    method = int(opt[O_METHOD])
    inv_dt = 1.0 / dt
    if shift:
        shift_by_one(U)
        shift_by_one(Up)
        shift_by_one(Dp)
    project(U, U, 0.0, lo, hi, U)
    J = forward_jac(x0, U, xdes, udes, p, Q, P, R, wf, dt, scale, X, SX, SA, SB, GA, GB)
    diag[D_J0] = J
    nfwd, it, gnorm, alpha, converged, stopped = 1, 0, 0.0, 0.0, 0.0, 0
    while it < max_iter:
        backward_gradient(U, xdes, udes, Q, P, R, wf, dt, X, GA, GB, SX, G)
        for k in range(N):
            for a in range(nu):
                D[k, a] = G[k, a] * inv_dt
        gnorm = projected_gradient_norm(U, D, lo, hi)
        if tol > 0.0 and gnorm <= tol:
            converged = 1.0
            break
        last = it == max_iter - 1 and tol <= 0.0
        if method == 0:
            J, alpha, n, collapsed = adaptive_step(
                x0, U, D, Ut, J, last, xdes, udes, p, Q, P, R, wf, dt, scale, lo, hi, X, Xt, SX, SA, SB, GA, GB,
                opt, lss,
            )  # fmt: skip
            if collapsed and tol > 0.0:
                hand_over(U, D, Up, Dp, lss, opt)
                method = 1
        elif method == 2:
            J, alpha, n, stopped = newton_step(
                x0, U, G, D, Ut, J, last, xdes, udes, p, Q, P, R, wf, dt, scale, lo, hi, X, Xt, SX, SA, SB, GA, GB,
                KK, GG, HH, VV, NM, NB, NV, NH, opt,
            )  # fmt: skip
            if stopped != 0 and tol > 0.0:  # offline: go on with BB steps to reach tol
                for k in range(N):
                    for a in range(nu):
                        D[k, a] = G[k, a] * inv_dt
                hand_over(U, D, Up, Dp, lss, opt)
                method = 1
                stopped = 0
        else:
            cauchy = it == 0 and fresh and opt[O_BB_CAUCHY] > 0.0
            J, alpha = bb_step(
                x0, U, D, Up, Dp, cauchy, last, xdes, udes, p, Q, P, R, wf, dt, scale, lo, hi, X, SX, SA, SB, GA,
                GB, opt, lss,
            )  # fmt: skip
            n = 1
        nfwd += n
        it += 1
        if stopped != 0:
            break
    diag[D_J] = J
    diag[D_ITER] = it
    diag[D_GNORM] = gnorm
    diag[D_STEP] = alpha
    diag[D_NFWD] = nfwd
    diag[D_CONV] = converged
    diag[D_STOP] = stopped


@numba.njit(cache=True)
def gradient(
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
    ws: np.ndarray,
    G_out: np.ndarray,
) -> float:
    """J and its exact gradient dJ/dU (not scaled) at ``U``; for checks and offline use."""
    N, nu = U.shape[0], U.shape[1]
    XX, V, GA, GB, SX, SA, SB, KK, GG, HH, VV, NM, NB, NV, NH = workspace_views(ws, N, nu)
    J = forward_jac(x0, U, xdes, udes, p, Q, P, R, wf, dt, scale, XX[0], SX, SA, SB, GA, GB)
    backward_gradient(U, xdes, udes, Q, P, R, wf, dt, XX[0], GA, GB, SX, G_out)
    return J
