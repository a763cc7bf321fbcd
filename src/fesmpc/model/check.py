"""A public finite-difference checker for Jacobians and gradients."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..errors import InputError

__all__ = ["DerivativeCheck", "check_derivative"]


@dataclass(frozen=True)
class DerivativeCheck:
    """Result of :func:`check_derivative`.

    Attributes
    ----------
    analytic, numeric : ndarray
        The derivative supplied and its central-difference estimate.
    max_abs_error : float
        Largest absolute difference.
    max_rel_error : float
        Largest entry-wise difference relative to ``max(|numeric|, floor)``, where ``floor`` is ``1e-3``
        times the largest ``|numeric|`` entry (so that entries near zero are compared against the scale
        of the whole derivative rather than against round-off).
    """

    analytic: np.ndarray
    numeric: np.ndarray
    max_abs_error: float
    max_rel_error: float

    def ok(self, rtol: float = 1e-6) -> bool:
        """Whether the relative error is within ``rtol``."""
        return self.max_rel_error <= rtol


def check_derivative(
    fun: Callable[[np.ndarray], np.ndarray | float],
    deriv: Callable[[np.ndarray], np.ndarray] | np.ndarray,
    x: np.ndarray,
    *,
    step: float | np.ndarray | None = None,
) -> DerivativeCheck:
    """Compare a derivative with fourth-order central differences of ``fun`` at ``x``.

    Parameters
    ----------
    fun : callable
        ``fun(x)`` returning a vector (Jacobian check) or a scalar (gradient check).
    deriv : callable or ndarray
        The derivative to check: ``deriv(x)`` or its value, shape ``(m, n)`` or ``(n,)``.
    x : ndarray, shape (n,)
        Point of evaluation.
    step : float or ndarray, optional
        Difference step per coordinate (default ``1e-4 * max(1, |x_i|)``).
    """
    x = np.asarray(x, dtype=float)
    if x.ndim != 1:
        raise InputError(f"`x` must be 1-D, got shape {x.shape}")
    h = np.full(x.shape, 1e-4) * np.maximum(1.0, np.abs(x)) if step is None else np.broadcast_to(step, x.shape)
    f0 = np.atleast_1d(np.asarray(fun(x), dtype=float))
    numeric: np.ndarray = np.empty((f0.size, x.size))
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h[i]
        fp1, fm1 = np.atleast_1d(fun(x + e)), np.atleast_1d(fun(x - e))
        fp2, fm2 = np.atleast_1d(fun(x + 2 * e)), np.atleast_1d(fun(x - 2 * e))
        numeric[:, i] = (8 * (fp1 - fm1) - (fp2 - fm2)) / (12 * h[i])
    analytic: np.ndarray = np.asarray(deriv(x) if callable(deriv) else deriv, dtype=float).reshape(numeric.shape)
    if np.ndim(fun(x)) == 0:
        numeric = numeric.reshape(-1)
        analytic = analytic.reshape(-1)
    err = np.abs(analytic - numeric)
    scale = max(float(np.max(np.abs(numeric))) * 1e-3, 1e-300)
    rel = err / np.maximum(np.abs(numeric), scale)
    return DerivativeCheck(analytic, numeric, float(err.max()), float(rel.max()))
