"""How acados solves the OCP at each control step (:class:`AcadosSettings`), and what a solve returns."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError

__all__ = ["MODES", "AcadosSettings", "AcadosSolution"]

#: The modes of :class:`AcadosSettings`.
MODES = ("rti", "sqp2", "sqp")


def _positive_int(value: object) -> bool:
    """Whether ``value`` is an integer (not a bool) of at least 1.

    Parameters
    ----------
    value : object
        The value checked.

    Returns
    -------
    bool
        True for a positive ``int`` or NumPy integer.
    """
    return not isinstance(value, bool) and isinstance(value, (int, np.integer)) and bool(value >= 1)


@dataclass(frozen=True)
class AcadosSettings:
    """How acados solves the OCP at each control step.

    Parameters
    ----------
    mode : {"rti", "sqp2", "sqp"}
        ``"rti"``: ``SQP_RTI``, one Gauss–Newton SQP iteration (one QP) per control step; ``"sqp2"``: ``SQP``
        with at most 2 iterations per step; ``"sqp"``: ``SQP`` up to ``max_iter`` iterations or the tolerance
        (a converged solve).
    max_iter : int or None
        SQP iterations per step for ``"sqp"`` [-] (default 200); must be None or 2 for ``"sqp2"`` and None for
        ``"rti"``.
    tol : float
        SQP stopping tolerance on the stationarity, equality, inequality and complementarity residuals [-]
        (``"sqp2"`` and ``"sqp"``).
    qp_solver : str
        acados' QP solver (default ``PARTIAL_CONDENSING_HPIPM``: HPIPM's Riccati-based interior point method).
    hpipm_mode : str
        HPIPM's mode: ``BALANCE`` (acados' default: each QP solved to HPIPM's relative tolerances), ``SPEED``,
        ``SPEED_ABS`` or ``ROBUST``. On the benchmark's closed loop ``SPEED_ABS`` is 1.5 to 1.7x faster per
        RTI step with a closed-loop cost as close to the converged one, but its QP solutions are inexact: SQP
        stalls above a tolerance of 1e-10 and 40 RTI iterations leave inputs 5e-4 from the optimum.
    qp_iter_max : int
        Iteration limit of the QP solver [-].
    """

    mode: str = "rti"
    max_iter: int | None = None
    tol: float = 1e-8
    qp_solver: str = "PARTIAL_CONDENSING_HPIPM"
    hpipm_mode: str = "BALANCE"
    qp_iter_max: int = 50

    def __post_init__(self) -> None:
        """Check the settings.

        Raises
        ------
        InputError
            If a setting is out of its range or does not fit the mode.
        """
        if self.mode not in MODES:
            raise InputError(f"acados `mode` must be one of {MODES}, got {self.mode!r}")
        if self.max_iter is not None:
            if not _positive_int(self.max_iter):
                raise InputError(f"`max_iter` must be a positive integer, got {self.max_iter!r}")
            if self.mode == "rti":
                raise InputError("`max_iter` is 1 by definition in mode 'rti'; leave it None")
            if self.mode == "sqp2" and self.max_iter != 2:
                raise InputError("mode 'sqp2' runs 2 iterations; use mode 'sqp' for another `max_iter`")
        if not (math.isfinite(self.tol) and self.tol > 0.0):
            raise InputError(f"`tol` must be a positive finite number, got {self.tol!r}")
        if self.hpipm_mode not in ("BALANCE", "SPEED", "SPEED_ABS", "ROBUST"):
            raise InputError(f"`hpipm_mode` must be BALANCE, SPEED, SPEED_ABS or ROBUST, got {self.hpipm_mode!r}")
        if not _positive_int(self.qp_iter_max):
            raise InputError(f"`qp_iter_max` must be a positive integer, got {self.qp_iter_max!r}")

    @property
    def sqp_iterations(self) -> int:
        """The SQP iteration limit per call of the solver [-]."""
        if self.mode == "rti":
            return 1
        if self.mode == "sqp2":
            return 2
        return 200 if self.max_iter is None else int(self.max_iter)


@dataclass(frozen=True)
class AcadosSolution:
    """Result of :meth:`AcadosNMPC.solve <fesmpc.bench_acados.AcadosNMPC.solve>`.

    Attributes
    ----------
    u : ndarray, shape (N,)
        Inputs ``u_0..u_{N-1}`` [-].
    x : ndarray, shape (N+1, 3)
        acados' states ``x_0..x_N`` (multiple shooting: equal to the Heun recursion under ``u`` once converged)
        [rad, rad/s, -].
    J : float
        Cost of ``u`` along the Heun recursion (acados' own evaluation) [-].
    status : int
        acados' return status (0 converged, 2 iteration limit, 3 minimum step, 4 QP failure).
    iterations : int
        SQP iterations [-].
    solve_time_s : float
        acados' own time of the solve (``time_tot``) [s].
    """

    u: np.ndarray
    x: np.ndarray
    J: float
    status: int
    iterations: int
    solve_time_s: float
