"""numba kernels shared by the step rules of the gradient-projection solver (the ``control/_gpm_*`` family).

The projection onto the input box and the norm of the projected gradient, the copies and the shift of the warm
start, and the Gauss-Newton Cauchy step along the gradient, which the Barzilai-Borwein rule takes after a change
of the problem (:mod:`fesmpc.control._gpm_first_order`) and the Newton rule where its own step finds no decrease
(:mod:`fesmpc.control._gpm_newton`). Bound to the stages of either problem through ``NX`` (the import below,
swapped by :func:`fesmpc.control.gpm.solver_kernels`).
"""

import math

import numba
import numpy as np

from fesmpc.control._gpm_stages3 import NX

__all__ = ["project_step", "projected_gradient_norm", "shift_by_one", "copy_to", "copy_states", "cauchy_step"]


@numba.njit(cache=True)
def project_step(u: np.ndarray, d: np.ndarray, alpha: float, umin: float, umax: float, out: np.ndarray) -> None:
    """``out = clip(u - alpha d, umin, umax)``."""
    for k in range(u.shape[0]):
        v = u[k] - alpha * d[k]
        if v < umin:
            v = umin
        elif v > umax:
            v = umax
        out[k] = v


@numba.njit(cache=True)
def projected_gradient_norm(u: np.ndarray, g: np.ndarray, umin: float, umax: float) -> float:
    """Euclidean norm of the gradient components not blocked by an active bound."""
    s = 0.0
    for k in range(u.shape[0]):
        gk = g[k]
        if (u[k] <= umin and gk > 0.0) or (u[k] >= umax and gk < 0.0):
            continue
        s += gk * gk
    return math.sqrt(s)


@numba.njit(cache=True)
def shift_by_one(v: np.ndarray) -> None:
    """Shift ``v`` one sample towards its start in place, its last value held (the warm start of the next
    control step)."""
    for k in range(v.shape[0] - 1):
        v[k] = v[k + 1]


@numba.njit(cache=True)
def copy_to(src: np.ndarray, dst: np.ndarray) -> None:
    """``dst[:] = src`` for vectors, without a temporary."""
    for k in range(src.shape[0]):
        dst[k] = src[k]


@numba.njit(cache=True)
def copy_states(src: np.ndarray, dst: np.ndarray) -> None:
    """``dst[:] = src`` for trajectories ``(N+1, NX)``, without a temporary."""
    for k in range(src.shape[0]):
        for i in range(NX):
            dst[k, i] = src[k, i]


@numba.njit(cache=True)
def cauchy_step(
    u: np.ndarray,
    d: np.ndarray,
    Q: np.ndarray,
    P: np.ndarray,
    R: float,
    dt: float,
    umin: float,
    umax: float,
    J1: np.ndarray,
    J2: np.ndarray,
    SC: np.ndarray,
) -> float:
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
