"""Constant stimulation (the isometric contraction tests)."""

from __future__ import annotations

import numpy as np

from ..defaults import DT_S
from ..errors import InputError
from .base import StepInfo
from .reference import ReferenceTrajectory

__all__ = ["ConstantStimulation"]


class ConstantStimulation:
    """Apply the same normalised stimulation at every sample (an isometric test).

    Parameters
    ----------
    u : float
        The normalised stimulation [-], in [0, 1].
    dt : float
        Control period [s].
    """

    name = "constant"
    #: Stages of the reference read beyond the current sample: none.
    horizon = 0

    def __init__(self, u: float, dt: float = DT_S) -> None:
        if not 0.0 <= float(u) <= 1.0:
            raise InputError(f"constant stimulation must be in [0, 1], got {u!r}")
        self.u = float(u)
        self.dt = float(dt)

    def reset(self) -> None:
        """Stateless."""

    def set_reference(self, reference: ReferenceTrajectory) -> None:
        """The reference is ignored."""

    def step(self, x_est: np.ndarray, k: int) -> float:
        """Return the constant stimulation."""
        return self.u

    def warmup(self) -> None:
        """Nothing to load (plain Python)."""

    def info(self) -> StepInfo:
        """No diagnostics."""
        return StepInfo()
