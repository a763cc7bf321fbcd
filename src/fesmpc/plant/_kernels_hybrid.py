"""numba kernels of the simulated hybrid leg: the 5-state model ``[theta, omega, a, mu, tau_mot]`` (the applied
motor torque last) integrated by RK4, stimulation delayed by the electromechanical delay, the motor's command
not (a drive has no such delay; its torque loop is the model's optional lag).

Without a lag the applied torque is the command: ``advance`` sets ``x[4]`` to it and the 4-state right-hand
side moves the rest. Kept small; :class:`fesmpc.plant.hybrid.HybridLeg` validates, allocates and calls them.
"""

import numba
import numpy as np

from fesmpc.model._kernels_hill_hybrid import muscle_torque, rhs4m, rhs4ml
from fesmpc.plant._kernels import disturbance

I_TAU_D = 21  # index of tau_d in the parameter vector (PARAM_NAMES)
N = 5


@numba.njit(cache=True)
def _deriv(
    x: np.ndarray,
    u: float,
    um: float,
    p: np.ndarray,
    t: float,
    pulses: np.ndarray,
    locked: bool,
    lagged: bool,
    out: np.ndarray,
) -> None:
    p[I_TAU_D] = disturbance(t, pulses)
    if lagged:
        rhs4ml(x, u, um, p, out)
    else:
        rhs4m(x, u, um, p, out)
        out[4] = 0.0
    if locked:
        out[0] = 0.0
        out[1] = 0.0


@numba.njit(cache=True)
def advance(
    x: np.ndarray,
    p: np.ndarray,
    u_cmd: float,
    um_cmd: float,
    t: float,
    h: float,
    n: int,
    delay_sub: int,
    ring: np.ndarray,
    head: int,
    pulses: np.ndarray,
    locked: bool,
    lagged: bool,
    work: np.ndarray,
) -> int:
    """Advance ``x`` (5,) by ``n`` RK4 substeps of ``h`` [s] from ``t`` under stimulation ``u_cmd`` [-] (through
    the ring buffer of the delay, as the one-input leg) and motor command ``um_cmd`` [N m]. ``work`` is (5, 5)
    scratch. Returns the new ring head; ``p``'s tau_d entry holds the last evaluation's disturbance."""
    k1, k2, k3, k4, tmp = work[0], work[1], work[2], work[3], work[4]
    if not lagged:
        x[4] = um_cmd
    L = ring.shape[0]
    for j in range(n):
        ring[head] = u_cmd
        idx = head - delay_sub
        if idx < 0:
            idx += L
        u = ring[idx]
        head += 1
        if head == L:
            head = 0
        tj = t + j * h
        _deriv(x, u, um_cmd, p, tj, pulses, locked, lagged, k1)
        for i in range(N):
            tmp[i] = x[i] + 0.5 * h * k1[i]
        _deriv(tmp, u, um_cmd, p, tj + 0.5 * h, pulses, locked, lagged, k2)
        for i in range(N):
            tmp[i] = x[i] + 0.5 * h * k2[i]
        _deriv(tmp, u, um_cmd, p, tj + 0.5 * h, pulses, locked, lagged, k3)
        for i in range(N):
            tmp[i] = x[i] + h * k3[i]
        _deriv(tmp, u, um_cmd, p, tj + h, pulses, locked, lagged, k4)
        for i in range(N):
            x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    return head


@numba.njit(cache=True)
def isometric_torque(x: np.ndarray, p: np.ndarray) -> float:
    """Extension torque on the load cell of a locked arm [N m]: the muscle's (fitness times its torque at the
    locked angle) and the motor's applied torque, both acting on the arm."""
    return x[3] * muscle_torque(x[0], 0.0, x[2], p) + x[4]
