"""numba kernel of the hybrid NMPC's steady-state target: how the holding torque is shared between the muscle
and the motor at a reference angle (``docs/hybrid.md``).

At rest at ``theta`` the motor must supply what the muscle, at activation ``a`` and fitness ``mu``, does not:
``tau(a) = -g0(a) / g1`` with ``g0(a)`` the knee's angular acceleration at rest with the motor off and ``g1``
its change per N m of motor torque (both from the generated hybrid model). The split minimises the OCP's
cost per unit time at rest, ``R a^2 + W (tau(a) / tau_max)^2 + wf (-mu_dot(a))`` (the stimulation's weight,
the motor's, and the rate of fitness loss the fatigue weight prices), over ``a`` in ``[0, u_max]`` with
``|tau(a)| <= tau_max``: a grid, then a golden-section search around its best point.
"""

import math

import numba
import numpy as np

from fesmpc.model._kernels_hill_hybrid import f4m

__all__ = ["static_split"]

_GRID = 24
_GOLDEN = 0.6180339887498949


@numba.njit(cache=True, inline="always")
def _split_cost(
    theta: float, a: float, mu: float, p: np.ndarray, R: float, W: float, wf: float, tau_max: float
) -> tuple[float, float]:
    """``(cost per unit time, motor torque [N m])`` of holding ``theta`` at activation ``a``."""
    r0 = f4m(theta, 0.0, a, mu, a, 0.0, p)
    r1 = f4m(theta, 0.0, a, mu, a, 1.0, p)
    g1 = r1[1] - r0[1]
    tau = -r0[1] / g1
    c = R * a * a + W * (tau / tau_max) ** 2 - wf * r0[3]
    if abs(tau) > tau_max:  # beyond the motor: priced steeply so that the search leaves it
        c += 1e6 * (abs(tau) / tau_max - 1.0) ** 2
    return c, tau


@numba.njit(cache=True)
def static_split(
    theta: float, mu: float, p: np.ndarray, R: float, W: float, wf: float, tau_max: float, u_max: float
) -> tuple[float, float]:
    """``(a, tau)``: the activation (= stimulation at rest) [-] and the motor torque [N m] that hold ``theta``
    [rad] at fitness ``mu`` at the least cost per unit time."""
    if u_max <= 0.0:
        return 0.0, _split_cost(theta, 0.0, mu, p, R, W, wf, tau_max)[1]
    best, best_c = 0.0, math.inf
    h = u_max / _GRID
    for i in range(_GRID + 1):
        c = _split_cost(theta, i * h, mu, p, R, W, wf, tau_max)[0]
        if c < best_c:
            best, best_c = i * h, c
    lo, hi = max(0.0, best - h), min(u_max, best + h)
    m1, m2 = hi - _GOLDEN * (hi - lo), lo + _GOLDEN * (hi - lo)
    c1 = _split_cost(theta, m1, mu, p, R, W, wf, tau_max)[0]
    c2 = _split_cost(theta, m2, mu, p, R, W, wf, tau_max)[0]
    for _ in range(40):  # each iteration keeps one interior point and its cost: one new evaluation
        if c1 <= c2:
            hi, m2, c2 = m2, m1, c1
            m1 = hi - _GOLDEN * (hi - lo)
            c1 = _split_cost(theta, m1, mu, p, R, W, wf, tau_max)[0]
        else:
            lo, m1, c1 = m1, m2, c2
            m2 = lo + _GOLDEN * (hi - lo)
            c2 = _split_cost(theta, m2, mu, p, R, W, wf, tau_max)[0]
    a = 0.5 * (lo + hi)
    return a, _split_cost(theta, a, mu, p, R, W, wf, tau_max)[1]
