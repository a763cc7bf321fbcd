"""The LQR controller on the same linearisation as the NMPC's terminal weight, for comparison."""

from __future__ import annotations

import math
import time

import numpy as np

from ..defaults import DT_S
from ..errors import InputError
from ..model import KneeModel, Participant
from .base import StepInfo, check_estimate
from .ocp import InputBox
from .reference import ReferenceTrajectory

__all__ = ["LQR"]


class LQR:
    """``u = u_eq - K (x - x_eq)``, clipped to the input bounds, with ``K = R^-1 B' P`` from the CARE.

    Parameters
    ----------
    model : KneeModel
        Model to linearise.
    Q, R : array-like, float
        Weights (the participant's).
    bounds : InputBox
        Output limits of the law.
    dt : float
        Control period [s].
    gain_angle : float or None
        Angle [rad] of the linearisation giving ``K`` (the chapter's 40 deg); None: re-linearise at each
        reference angle. The equilibrium ``(x_eq, u_eq)`` always follows the reference.
    """

    name = "lqr"
    #: Stages of the reference read beyond the current sample: none.
    horizon = 0

    def __init__(
        self,
        model: KneeModel,
        Q: np.ndarray,
        R: float,
        bounds: InputBox | None = None,
        dt: float = DT_S,
        gain_angle: float | None = math.radians(40.0),
    ) -> None:
        self.model = model
        self.Q = np.asarray(Q, dtype=float)
        self.R = float(R)
        self.bounds = bounds or InputBox()
        self.dt = float(dt)
        self.gain_angle = gain_angle
        self._K: dict[float, np.ndarray] = {}
        self._reference: ReferenceTrajectory | None = None
        self._t = 0.0

    @classmethod
    def for_participant(cls, participant: Participant, *, model: KneeModel | None = None, dt: float = DT_S) -> LQR:
        """LQR with the participant's Q, R and current limit.

        Parameters
        ----------
        participant : Participant
            Gives the weights ``Q``, ``R`` and the upper input bound ``min(1, stimulation.u_max)``.
        model : KneeModel, optional
            Model to linearise (default: the participant's parameters with the chapter's muscle model).
        dt : float
            Control period [s].
        """
        model = model or KneeModel(participant.params)
        return cls(model, participant.Q, participant.R, InputBox(0.0, min(1.0, participant.stimulation.u_max)), dt)

    def gain(self, theta: float) -> np.ndarray:
        """State-feedback gain ``K`` (3,) for the linearisation at ``theta`` [rad].

        Parameters
        ----------
        theta : float
            Reference knee flexion angle [rad]; ignored when ``gain_angle`` is set (the gain is that angle's).
            Gains are cached per angle.
        """
        key = self.gain_angle if self.gain_angle is not None else theta
        K = self._K.get(key)
        if K is None:
            lin = self.model.linearize(key)
            P = self.model.terminal_weight(key, self.Q, self.R)
            K = (lin.B.T @ P / self.R).ravel()
            self._K[key] = K
        return K

    def reset(self) -> None:
        """Stateless: nothing to forget."""

    def set_reference(self, reference: ReferenceTrajectory) -> None:
        """Use ``reference`` from now on.

        Parameters
        ----------
        reference : ReferenceTrajectory
            The reference sampled on the control grid (its ``xdes``, ``udes`` and ``active`` per sample).
        """
        self._reference = reference

    def step(self, x_est: np.ndarray, k: int) -> float:
        """Normalised stimulation for ``x_est`` at sample ``k`` (0 where the reference is off).

        Parameters
        ----------
        x_est : ndarray, shape (3,)
            Estimated state ``[theta [rad], omega [rad/s], a [-]]``.
        k : int
            Sample index on the control grid (the reference's index, time ``k dt``).
        """
        t0 = time.perf_counter()
        check_estimate(x_est)
        ref = self._reference
        if ref is None:
            raise InputError("LQR has no reference: call set_reference() first")
        if not ref.active[k]:
            self._t = time.perf_counter() - t0
            return 0.0
        xd = ref.xdes[k]
        K = self.gain(float(xd[0]))
        u = ref.udes[k] - float(K @ (np.asarray(x_est) - xd))
        u = min(max(u, self.bounds.lower), self.bounds.upper)
        self._t = time.perf_counter() - t0
        return u

    def warmup(self) -> None:
        """Nothing to load (plain Python)."""

    def info(self) -> StepInfo:
        """Diagnostics of the last step."""
        return StepInfo(solve_time_s=self._t)
