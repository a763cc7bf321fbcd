"""numba kernels of the gradient-projection method (GRAMPC-style) for the discrete OCP of docs/nmpc.md: the solve.

Kept together and small. Each kernel only computes: the Python wrappers in :mod:`fesmpc.control.gpm` validate,
allocate the workspace once and call :func:`gpm_solve`. This module holds the iterations' loop (warm start,
gradient, the step rule's iteration, the diagnostics), the layout of its packed arguments and of its workspace;
the step rules are in :mod:`fesmpc.control._gpm_first_order` (adaptive line search, Barzilai-Borwein) and
:mod:`fesmpc.control._gpm_newton` (projected Gauss-Newton with a Riccati sweep), the kernels they share in
:mod:`fesmpc.control._gpm_common` and the indices into the small vectors in :mod:`fesmpc.control._gpm_layout`
(re-exported here, where the wrappers read them). The stages of the problem (simulation, cost, its exact
gradient by the adjoint of the Heun map) come from a stage module that defines ``NX``, ``NJ``,
``forward_cost``, ``forward_cost3``, ``forward_jac``, ``backward_gradient`` and ``simulate``:
:mod:`fesmpc.control._gpm_stages3` (the chapter's 3 states ``[theta, omega, a]``) as written here, or
:mod:`fesmpc.control._gpm_stages4` (with the fitness ``mu``), which :func:`fesmpc.control.gpm.solver_kernels`
binds in place of the import below (and this family's modules with it). The hot loops work on scalars and flat
arrays (no array views are created per stage, so nothing is reference-counted or allocated inside the loops).
"""

import numba
import numpy as np

from fesmpc.control._gpm_common import project_step, projected_gradient_norm, shift_by_one
from fesmpc.control._gpm_first_order import adaptive_step, bb_step, hand_over
from fesmpc.control._gpm_layout import (
    D_CONV,
    D_GNORM,
    D_ITER,
    D_J,
    D_J0,
    D_NFWD,
    D_STEP,
    D_STOP,
    N_DIAG,
    N_LSS,
    N_OPT,
    NT_NO_DECREASE,
    NT_SMALL,
    O_BB_CAUCHY,
    O_BB_MAX,
    O_BB_MIN,
    O_DT,
    O_LS_ADAPT,
    O_LS_INIT,
    O_LS_IVL,
    O_LS_MAX,
    O_LS_MIN,
    O_LS_TOL,
    O_MAXIT,
    O_METHOD,
    O_NT_DUTOL,
    O_NT_SIGMA,
    O_NT_TRIALS,
    O_R,
    O_TOL,
    O_UMAX,
    O_UMIN,
    O_WFAT,
    S_BB,
    S_FIT,
    S_HI,
    S_LO,
    S_MID,
)
from fesmpc.control._gpm_newton import newton_step
from fesmpc.control._gpm_stages3 import NJ, NX, backward_gradient, forward_jac, simulate

__all__ = [
    "gpm_solve",
    "gradient",
    "simulate",
    "workspace_size",
    "workspace_views",
    "S_X0",
    "S_OPT",
    "S_LSS",
    "S_DIAG",
    "N_S",
    "NK",
    "N_SCRATCH",
    # the indices of fesmpc.control._gpm_layout, read by the wrappers from the bound module
    "O_DT",
    "O_UMIN",
    "O_UMAX",
    "O_R",
    "O_MAXIT",
    "O_TOL",
    "O_METHOD",
    "O_LS_MIN",
    "O_LS_MAX",
    "O_LS_ADAPT",
    "O_LS_TOL",
    "O_BB_MIN",
    "O_BB_MAX",
    "O_LS_INIT",
    "O_LS_IVL",
    "O_WFAT",
    "O_NT_SIGMA",
    "O_NT_TRIALS",
    "O_BB_CAUCHY",
    "O_NT_DUTOL",
    "N_OPT",
    "S_LO",
    "S_MID",
    "S_HI",
    "S_FIT",
    "S_BB",
    "N_LSS",
    "D_J",
    "D_ITER",
    "D_GNORM",
    "D_STEP",
    "D_J0",
    "D_NFWD",
    "D_CONV",
    "D_STOP",
    "N_DIAG",
    "NT_SMALL",
    "NT_NO_DECREASE",
]

# layout of the small-vector argument `S` of gpm_solve: x0 | opt | lss | diag
S_X0 = 0
S_OPT = S_X0 + NX
S_LSS = S_OPT + N_OPT
S_DIAG = S_LSS + N_LSS
N_S = S_DIAG + N_DIAG


# columns of the Newton rule's per-stage storage KG: the feedback law's gain K (NX) and feed-forward kappa, the
# stage's status (0 free, -1 fixed at the lower bound, 1 at the upper) and its step when fixed
NK = NX + 3
# the Newton rule's scratch: S, A'S (NX x NX each), s, S B, A'S B (NX each)
N_SCRATCH = 2 * NX * NX + 3 * NX


def workspace_size(N: int) -> int:
    """Length of the flat workspace of :func:`gpm_solve` for horizon ``N``."""
    return 2 * (N + 1) * NX + 3 * N * NJ + 7 * N + N * NK + N_SCRATCH


@numba.njit(cache=True)
def workspace_views(ws: np.ndarray, N: int) -> tuple[np.ndarray, ...]:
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


# inlined into gpm_solve (numba IR): as an ordinary call, passing its 20 arrays cost about 2 us a solve (+4 % at
# 5 BB iterations, P1, N = 50)
@numba.njit(cache=True, inline="always")
def _iteration(
    method: int,
    first: bool,
    last: bool,
    x0: np.ndarray,
    u: np.ndarray,
    g: np.ndarray,
    d: np.ndarray,
    ut: np.ndarray,
    up: np.ndarray,
    dp: np.ndarray,
    J: float,
    xdes: np.ndarray,
    udes: np.ndarray,
    p: np.ndarray,
    Q: np.ndarray,
    P: np.ndarray,
    X: np.ndarray,
    Xt: np.ndarray,
    J1: np.ndarray,
    J2: np.ndarray,
    GM: np.ndarray,
    KG: np.ndarray,
    SC: np.ndarray,
    opt: np.ndarray,
    lss: np.ndarray,
) -> tuple[float, float, int, int, int]:
    """One iteration of step rule ``method`` on ``u`` in place, from cost ``J``, the gradient ``g`` and the
    direction ``d`` (the gradient per unit time) at ``u``; ``first``: the first iteration of a solve whose
    problem changed beyond the shift, ``last``: the last one of a real-time solve (the Jacobians at the new
    point are not needed).

    Returns ``(J, step, forward simulations, the step rule of the next iteration, stop)``. In offline mode
    (``opt[O_TOL] > 0``) a collapsed adaptive line search, or a Newton step that found no decrease or
    converged, hands over to Barzilai-Borwein steps (rule 1, :func:`fesmpc.control._gpm_first_order.hand_over`)
    so that the tolerance is reached; ``stop`` is nonzero only in real-time mode, where the Newton rule's
    ``NT_SMALL`` or ``NT_NO_DECREASE`` ends the solve.
    """
    dt = opt[O_DT]
    umin = opt[O_UMIN]
    umax = opt[O_UMAX]
    R = opt[O_R]
    wf = opt[O_WFAT]
    tol = opt[O_TOL]
    if method == 0:
        J, alpha, n, collapsed = adaptive_step(
            x0, u, d, ut, J, last, xdes, udes, p, Q, P, R, wf, dt, umin, umax, X, Xt, J1, J2, opt, lss
        )
        if collapsed and tol > 0.0:
            hand_over(u, d, up, dp, lss, opt)
            method = 1
        return J, alpha, n, method, 0
    if method == 2:
        J, alpha, n, stop = newton_step(
            x0, u, g, d, ut, J, last, xdes, udes, p, Q, P, R, wf, dt, umin, umax, X, Xt, J1, J2, GM, KG, SC, opt
        )
        if stop != 0:  # converged, or no decrease found
            if tol <= 0.0:  # real-time mode: the remaining iterations would find nothing new
                return J, alpha, n, method, stop
            inv_dt = 1.0 / dt
            for k in range(u.shape[0]):  # offline mode: go on with BB steps to reach tol, as the adaptive rule does
                d[k] = g[k] * inv_dt
            hand_over(u, d, up, dp, lss, opt)
            method = 1
        return J, alpha, n, method, 0
    cauchy = first and opt[O_BB_CAUCHY] > 0.0
    J, alpha = bb_step(
        x0, u, d, up, dp, cauchy, last, xdes, udes, p, Q, P, R, wf, dt, umin, umax, X, J1, J2, SC, opt, lss
    )
    return J, alpha, 1, method, 0


@numba.njit(cache=True)
def gpm_solve(
    S: np.ndarray,
    u: np.ndarray,
    xdes: np.ndarray,
    udes: np.ndarray,
    p: np.ndarray,
    Q: np.ndarray,
    P: np.ndarray,
    ws: np.ndarray,
    shift: bool,
    fresh: bool,
) -> None:
    """Run the gradient iterations on ``u`` in place (``u`` is the warm start).

    ``S`` packs (few arguments keep the call cheap) the initial state ``x0`` (NX), the settings ``opt``
    (O_* indices), the step-size state ``lss`` that persists across control steps (S_* indices) and the
    diagnostics ``diag`` it writes (D_* indices); ``ws`` is the flat workspace (:func:`workspace_size`). Method 0:
    adaptive line search (:func:`fesmpc.control._gpm_first_order.adaptive_step`); method 1: Barzilai-Borwein
    step (:func:`fesmpc.control._gpm_first_order.bb_step`); method 2: projected Gauss-Newton step with a Riccati
    sweep (:func:`fesmpc.control._gpm_newton.newton_step`); each iteration by :func:`_iteration`.
    Real-time mode (``opt[O_TOL] <= 0``): exactly ``opt[O_MAXIT]`` iterations (the Newton rule stops early once
    its step finds no decrease at the rounding of J, or changes no input by more than ``opt[O_NT_DUTOL]``:
    converged). Offline mode: until the
    projected gradient norm is at most ``opt[O_TOL]``; there, once the adaptive line search has collapsed
    (near the optimum the cost changes of its trial steps fall below the rounding of J, it sees no decrease,
    shrinks its interval to ``ls_min`` and would stay put), the remaining iterations take Barzilai-Borwein
    steps (:func:`fesmpc.control._gpm_first_order.hand_over`). With ``shift`` the warm start is first shifted by
    one sample (the previous control step's solution). ``fresh``: the problem changed beyond the shift (the BB
    rule then starts with the Cauchy step, where ``opt[O_BB_CAUCHY]`` says so).
    """
    N = u.shape[0]
    x0, opt, lss, diag = S[S_X0:S_OPT], S[S_OPT:S_LSS], S[S_LSS:S_DIAG], S[S_DIAG:N_S]
    X, Xt, J1, J2, V, GM, KG, SC = workspace_views(ws, N)
    dt, umin, umax, R, wf = opt[O_DT], opt[O_UMIN], opt[O_UMAX], opt[O_R], opt[O_WFAT]
    max_iter = int(opt[O_MAXIT])
    tol = opt[O_TOL]
    method = int(opt[O_METHOD])
    inv_dt = 1.0 / dt
    g, d, ut, up, dp = V[0], V[1], V[2], V[3], V[4]  # gradient, direction, trial, the BB pair
    if shift:
        shift_by_one(u)
        shift_by_one(up)
        shift_by_one(dp)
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
        first = it == 0 and fresh
        J, alpha, n, method, stopped = _iteration(
            method, first, last, x0, u, g, d, ut, up, dp, J, xdes, udes, p, Q, P, X, Xt, J1, J2, GM, KG, SC, opt, lss
        )
        nfwd += n
        it += 1
        if stopped != 0:  # real-time mode, the Newton rule converged or found no decrease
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
    g_out: np.ndarray,
) -> float:
    """J and its exact gradient dJ/du (not scaled) at ``u``; for checks and offline use."""
    J = forward_jac(x0, u, xdes, udes, p, Q, P, R, wf, dt, X, J1, J2)
    backward_gradient(u, xdes, udes, Q, P, R, wf, dt, X, J1, J2, g_out)
    return J
