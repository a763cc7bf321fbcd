"""numba kernel of the steady-state target: the equilibrium activation and input that hold each reference
angle under the model's current parameters (an observer's disturbance and fitness), recomputed every sample
by the offset-free and fatigue-aware NMPC. Bound to a muscle model through its generated ``fjac3``: Newton's
method on ``omega_dot(theta, 0, a) = 0`` with the derived ``d omega_dot / d a`` (exact in one step for the
Hill model, whose torque is linear in the activation)."""

import numba
import numpy as np

from fesmpc.model._kernels_hill import fjac3


@numba.njit(cache=True)
def equilibrium_activation(theta: float, p: np.ndarray, a: float, a_max: float) -> float:
    """The activation in ``[0, a_max]`` that holds ``theta`` still under ``p``, by Newton's method from ``a``;
    a bound where the angle needs more (or less) than the muscle can give."""
    for _ in range(20):
        r = fjac3(theta, 0.0, a, a, p)
        slope = r[8]  # d omega_dot / d a: A[1, 2]
        if slope == 0.0:
            break
        step = r[1] / slope
        a_new = min(max(a - step, 0.0), a_max)
        if abs(a_new - a) < 1e-14:
            a = a_new
            break
        a = a_new
    return a


@numba.njit(cache=True)
def targets(xdes: np.ndarray, udes: np.ndarray, p: np.ndarray, a_max: float) -> None:
    """Fill ``xdes[:, 2]`` and ``udes`` with the equilibrium of each angle in ``xdes[:, 0]`` (velocity 0),
    solving once per run of equal angles."""
    a = 0.5 * a_max
    prev = -1e300
    for k in range(xdes.shape[0]):
        th = xdes[k, 0]
        if th != prev:
            a = equilibrium_activation(th, p, a, a_max)
            prev = th
        xdes[k, 1] = 0.0
        xdes[k, 2] = a
        udes[k] = a
