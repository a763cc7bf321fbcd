"""Open-loop stimulation: a schedule given in advance, one value per sample (the identification tests)."""

from __future__ import annotations

import numpy as np

from ..defaults import DT_S
from ..errors import InputError
from .base import StepInfo
from .reference import ReferenceTrajectory

__all__ = ["OpenLoopStimulation"]


class OpenLoopStimulation:
    """Apply ``u[k]`` at sample ``k`` whatever the measurement (0 after the schedule ends).

    Parameters
    ----------
    u : array-like, shape (K,)
        Normalised stimulation of each sample [-], in [0, 1].
    dt : float
        Control period [s].
    """

    name = "open-loop"
    #: Stages of the reference read beyond the current sample: none.
    horizon = 0

    def __init__(self, u: np.ndarray, dt: float = DT_S) -> None:
        u = np.asarray(u, dtype=float)
        if u.ndim != 1 or not np.all(np.isfinite(u)) or (u.size and (u.min() < 0.0 or u.max() > 1.0)):
            raise InputError("an open-loop schedule must be a 1-D array of finite values in [0, 1]")
        self.u = u
        self.dt = float(dt)

    def reset(self) -> None:
        """Stateless."""

    def set_reference(self, reference: ReferenceTrajectory) -> None:
        """The reference is ignored."""

    def step(self, x_est: np.ndarray, k: int) -> float:
        """Return the scheduled stimulation of sample ``k``."""
        return float(self.u[k]) if 0 <= k < self.u.size else 0.0

    def warmup(self) -> None:
        """Nothing to load (plain Python)."""

    def info(self) -> StepInfo:
        """No diagnostics."""
        return StepInfo()
