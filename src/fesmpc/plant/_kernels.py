"""numba kernels of the simulated leg: fine RK4 integration of the 4-state model (fatigue state included),
stimulation held between control samples and delayed by the electromechanical delay, disturbance pulses.

Kept small; the Python class :class:`fesmpc.plant.SimulatedLeg` validates, allocates and calls them.
"""

import math

import numba
import numpy as np

from fesmpc.model._kernels_hill import muscle_torque, rhs4 as rhs

I_TAU_D = 21  # index of tau_d in the parameter vector (PARAM_NAMES)


@numba.njit(cache=True)
def disturbance(t: float, pulses: np.ndarray) -> float:
    """Sum of half-sine torque pulses ``pulses[i] = (t_start [s], duration [s], peak [N m])`` at ``t``."""
    tau = 0.0
    for i in range(pulses.shape[0]):
        t0 = pulses[i, 0]
        T = pulses[i, 1]
        if t0 <= t < t0 + T:
            tau += pulses[i, 2] * math.sin(math.pi * (t - t0) / T)
    return tau


@numba.njit(cache=True)
def _deriv(x: np.ndarray, u: float, p: np.ndarray, t: float, pulses: np.ndarray, locked: bool, out: np.ndarray) -> None:
    p[I_TAU_D] = disturbance(t, pulses)
    rhs(x, u, p, out)
    if locked:
        out[0] = 0.0
        out[1] = 0.0


@numba.njit(cache=True)
def advance(
    x: np.ndarray,
    p: np.ndarray,
    u_cmd: float,
    t: float,
    h: float,
    n: int,
    delay_sub: int,
    ring: np.ndarray,
    head: int,
    pulses: np.ndarray,
    locked: bool,
    k1: np.ndarray,
    k2: np.ndarray,
    k3: np.ndarray,
    k4: np.ndarray,
    tmp: np.ndarray,
) -> int:
    """Advance the leg state ``x`` (4,) by ``n`` RK4 substeps of ``h`` [s] from time ``t``.

    The command ``u_cmd`` enters a ring buffer of substep inputs and is applied ``delay_sub`` substeps
    later (the electromechanical delay). ``locked``: isometric test, angle and velocity held. Returns the new
    ring head. ``p`` is modified (its tau_d entry holds the disturbance of the last evaluation).
    """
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
        _deriv(x, u, p, tj, pulses, locked, k1)
        for i in range(4):
            tmp[i] = x[i] + 0.5 * h * k1[i]
        _deriv(tmp, u, p, tj + 0.5 * h, pulses, locked, k2)
        for i in range(4):
            tmp[i] = x[i] + 0.5 * h * k2[i]
        _deriv(tmp, u, p, tj + 0.5 * h, pulses, locked, k3)
        for i in range(4):
            tmp[i] = x[i] + h * k3[i]
        _deriv(tmp, u, p, tj + h, pulses, locked, k4)
        for i in range(4):
            x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    return head


@numba.njit(cache=True)
def isometric_torque(x: np.ndarray, p: np.ndarray) -> float:
    """Extension torque on the load cell [N m]: fitness times muscle torque at the locked angle."""
    return x[3] * muscle_torque(x[0], 0.0, x[2], p)


@numba.njit(cache=True)
def simulate(
    x: np.ndarray,
    p: np.ndarray,
    u: np.ndarray,
    h: float,
    n: int,
    delay_sub: int,
    ring: np.ndarray,
    head: int,
    pulses: np.ndarray,
    t0: float,
    dt: float,
    locked: bool,
    theta_out: np.ndarray,
    torque_out: np.ndarray,
    work: np.ndarray,
) -> int:
    """Open-loop record: for each sample ``k`` read the angle and load-cell torque into ``theta_out[k]`` and
    ``torque_out[k]``, then apply ``u[k]`` for one period ``dt`` [s] (``n`` substeps of ``h``), as a session
    does with a rig. ``x``, ``ring`` and ``p`` carry on (the leg's state); returns the new ring head.
    ``work`` is (5, 4) scratch.
    """
    for k in range(u.shape[0]):
        t = t0 + k * dt
        theta_out[k] = x[0]
        if locked:
            torque_out[k] = isometric_torque(x, p)
        else:
            torque_out[k] = disturbance(t, pulses)
        head = advance(
            x, p, u[k], t, h, n, delay_sub, ring, head, pulses, locked, work[0], work[1], work[2], work[3], work[4]
        )
    return head
