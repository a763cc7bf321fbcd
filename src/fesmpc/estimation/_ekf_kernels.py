"""numba kernels of the extended Kalman filters of :mod:`fesmpc.estimation.ekf`: the Heun prediction of the
augmented state with the exact Jacobian of the Heun map, the covariance propagation and the update with the
measured angle. Kept small; the Python class validates and allocates the workspaces once.

The model functions are the generated ``fjacd3`` / ``fjacd4`` (right-hand side, Jacobians and derivatives by
the disturbance parameters, derived by SymPy from the one symbolic model), bound to the muscle model by
:func:`fesmpc.model.kernels.bind`. Augmented state: the model's ``n`` states, then one disturbance ``d`` that
enters the model as ``p[idx] = base + scale d`` (a torque offset, or a gain on the fitness parameter) and is a
random walk.
"""

import numba
import numpy as np

from fesmpc.model._kernels_hill import fjacd3, fjacd4


@numba.njit(cache=True)
def _augment(r: tuple[float, ...], n: int, col: int, scale: float, Ab: np.ndarray) -> None:
    """The augmented continuous Jacobian ``[[A, scale F_col], [0, 0]]`` from a ``fjacd`` tuple ``r``."""
    nz = n + 1
    off = n + n * n + n + col * n
    for i in range(nz):
        for j in range(nz):
            Ab[i, j] = 0.0
    for i in range(n):
        for j in range(n):
            Ab[i, j] = r[n + n * i + j]
        Ab[i, n] = scale * r[off + i]


@numba.njit(cache=True)
def _propagate(
    Pz: np.ndarray, A1: np.ndarray, A2: np.ndarray, dt: float, Qn: np.ndarray, Phi: np.ndarray, T: np.ndarray
) -> None:
    """``Pz <- Phi Pz Phi' + Qn`` with ``Phi = I + dt/2 (A1 + A2 (I + dt A1))``, the Jacobian of the Heun step
    (``A1``, ``A2``: the augmented Jacobians at its two evaluation points)."""
    nz = Pz.shape[0]
    h2 = 0.5 * dt
    for i in range(nz):
        for j in range(nz):
            s = 0.0
            for k in range(nz):
                s += A2[i, k] * A1[k, j]
            Phi[i, j] = h2 * (A1[i, j] + A2[i, j] + dt * s)
        Phi[i, i] += 1.0
    for i in range(nz):  # T = Phi Pz
        for j in range(nz):
            s = 0.0
            for k in range(nz):
                s += Phi[i, k] * Pz[k, j]
            T[i, j] = s
    for i in range(nz):  # Pz = T Phi' + Qn
        for j in range(nz):
            s = 0.0
            for k in range(nz):
                s += T[i, k] * Phi[j, k]
            Pz[i, j] = s + Qn[i, j]


@numba.njit(cache=True)
def predict3(
    z: np.ndarray,
    Pz: np.ndarray,
    u: float,
    p: np.ndarray,
    col: int,
    scale: float,
    dt: float,
    Qn: np.ndarray,
    A1: np.ndarray,
    A2: np.ndarray,
    Phi: np.ndarray,
    T: np.ndarray,
) -> None:
    """One Heun step of ``z = [theta, omega, a, d]`` under the held input ``u`` (``p`` already holds the
    disturbance), and the covariance propagated with the step's exact Jacobian."""
    r1 = fjacd3(z[0], z[1], z[2], u, p)
    r2 = fjacd3(z[0] + dt * r1[0], z[1] + dt * r1[1], z[2] + dt * r1[2], u, p)
    _augment(r1, 3, col, scale, A1)
    _augment(r2, 3, col, scale, A2)
    h2 = 0.5 * dt
    for i in range(3):
        z[i] += h2 * (r1[i] + r2[i])
    _propagate(Pz, A1, A2, dt, Qn, Phi, T)


@numba.njit(cache=True)
def predict4(
    z: np.ndarray,
    Pz: np.ndarray,
    u: float,
    p: np.ndarray,
    col: int,
    scale: float,
    dt: float,
    Qn: np.ndarray,
    A1: np.ndarray,
    A2: np.ndarray,
    Phi: np.ndarray,
    T: np.ndarray,
) -> None:
    """As :func:`predict3` for ``z = [theta, omega, a, mu, d]`` (the fitness ``mu`` by its fatigue dynamics)."""
    r1 = fjacd4(z[0], z[1], z[2], z[3], u, p)
    r2 = fjacd4(z[0] + dt * r1[0], z[1] + dt * r1[1], z[2] + dt * r1[2], z[3] + dt * r1[3], u, p)
    _augment(r1, 4, col, scale, A1)
    _augment(r2, 4, col, scale, A2)
    h2 = 0.5 * dt
    for i in range(4):
        z[i] += h2 * (r1[i] + r2[i])
    _propagate(Pz, A1, A2, dt, Qn, Phi, T)


@numba.njit(cache=True)
def update_angle(z: np.ndarray, Pz: np.ndarray, y: float, Rn: float, K: np.ndarray, T: np.ndarray) -> float:
    """Measurement update with the angle ``y = z[0] + v``, ``var(v) = Rn``, in Joseph form (the covariance
    stays symmetric and positive definite). Returns the innovation [rad]."""
    nz = z.shape[0]
    S = Pz[0, 0] + Rn
    nu = y - z[0]
    for i in range(nz):
        K[i] = Pz[i, 0] / S
    for i in range(nz):
        z[i] += K[i] * nu
    for i in range(nz):  # T = (I - K e0') Pz
        for j in range(nz):
            T[i, j] = Pz[i, j] - K[i] * Pz[0, j]
    for i in range(nz):  # Pz = T (I - K e0')' + Rn K K'
        for j in range(nz):
            Pz[i, j] = T[i, j] - T[i, 0] * K[j] + Rn * K[i] * K[j]
    return nu


@numba.njit(cache=True)
def clamp(z: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
    """Keep each entry of ``z`` within ``[lo, hi]`` (the physical range of activation and fitness)."""
    for i in range(z.shape[0]):
        z[i] = min(max(z[i], lo[i]), hi[i])
