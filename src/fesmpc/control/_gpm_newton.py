"""numba kernels of the Newton step rule of the gradient-projection solver (the ``control/_gpm_*`` family).

One projected Gauss-Newton iteration: the Jacobians of the Heun map per stage, the box-constrained
Gauss-Newton step by a primal-dual active set with a Riccati sweep per guess (backward: every stage's feedback
law; forward: the laws clipped to the input box), a backtracking line search with Armijo's condition along its
projection arc, and where that finds no decrease the Gauss-Newton Cauchy step along the gradient
(:func:`fesmpc.control._gpm_common.cauchy_step`). :func:`fesmpc.control._gpm_kernels.gpm_solve` calls
:func:`newton_step`; the stages' storage ``GM`` (the Jacobians), ``KG`` (the laws) and ``SC`` (scratch) are
views of its workspace. Bound to the stages of either problem (the imports below, swapped by
:func:`fesmpc.control.gpm.solver_kernels`).
"""

import numba
import numpy as np

from fesmpc.control._gpm_common import cauchy_step, copy_states, copy_to, project_step
from fesmpc.control._gpm_layout import NT_NO_DECREASE, NT_SMALL, O_NT_DUTOL, O_NT_SIGMA, O_NT_TRIALS, O_TOL
from fesmpc.control._gpm_stages3 import NX, forward_cost, forward_jac

__all__ = ["newton_step", "N_PASSES"]

# the Newton rule's most Riccati sweeps per iteration (its primal-dual active set: one per guess)
N_PASSES = 6


@numba.njit(cache=True)
def _heun_jacobians(J1: np.ndarray, J2: np.ndarray, dt: float, GM: np.ndarray) -> None:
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
def _riccati_direction(
    u: np.ndarray,
    g: np.ndarray,
    xdes: np.ndarray,
    udes: np.ndarray,
    Q: np.ndarray,
    P: np.ndarray,
    R: float,
    wf: float,
    dt: float,
    umin: float,
    umax: float,
    X: np.ndarray,
    GM: np.ndarray,
    KG: np.ndarray,
    SC: np.ndarray,
    d: np.ndarray,
) -> tuple[float, float, bool]:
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
def _riccati_backward(
    u: np.ndarray,
    xdes: np.ndarray,
    udes: np.ndarray,
    Q: np.ndarray,
    P: np.ndarray,
    R: float,
    wf: float,
    dt: float,
    X: np.ndarray,
    GM: np.ndarray,
    KG: np.ndarray,
    SC: np.ndarray,
) -> None:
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
    _terminal_value(S, s, Q, P, X, xdes, h2, wf)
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
def _terminal_value(
    S: np.ndarray, s: np.ndarray, Q: np.ndarray, P: np.ndarray, X: np.ndarray, xdes: np.ndarray, h2: float, wf: float
) -> None:
    """The value function at the end of the horizon, ``V_N(dx) = dx' S dx + 2 s' dx`` (``S`` row-major): the
    terminal weight ``h2 Q + P`` on the tracked states, ``-wf/2`` on the fitness (the linear term of its loss)."""
    N = X.shape[0] - 1
    nn = NX * NX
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


@numba.njit(cache=True)
def _riccati_forward(
    u: np.ndarray,
    g: np.ndarray,
    umin: float,
    umax: float,
    GM: np.ndarray,
    KG: np.ndarray,
    SC: np.ndarray,
    d: np.ndarray,
) -> tuple[float, float, int]:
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
    x0: np.ndarray,
    u: np.ndarray,
    g: np.ndarray,
    d: np.ndarray,
    ut: np.ndarray,
    J: float,
    last: bool,
    trials: int,
    rounding: bool,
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
) -> tuple[float, float, int]:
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
            copy_to(ut, u)
            copy_states(Xt, X)
            return Jn, alpha, nfwd
        alpha *= 0.5
    return J, 0.0, nfwd


@numba.njit(cache=True)
def newton_step(
    x0: np.ndarray,
    u: np.ndarray,
    g: np.ndarray,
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
    GM: np.ndarray,
    KG: np.ndarray,
    SC: np.ndarray,
    opt: np.ndarray,
) -> tuple[float, float, int, int]:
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
        rounding = gd > -1e-10 * abs(J)
        Jn, alpha, nfwd = _armijo_search(
            x0, u, g, d, ut, J, last, trials, rounding, xdes, udes, p, Q, P, R, wf, dt, umin, umax, X, Xt, J1, J2, opt
        )
        if alpha > 0.0:
            return Jn, alpha, nfwd, 0
    # the Gauss-Newton Cauchy step along the gradient (per unit time, GRAMPC's scaling)
    inv_dt = 1.0 / dt
    for k in range(u.shape[0]):
        d[k] = g[k] * inv_dt
    c = cauchy_step(u, d, Q, P, R, dt, umin, umax, J1, J2, SC)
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
