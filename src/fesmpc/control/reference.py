"""Reference trajectories sampled on the control grid, with the equilibrium input of each angle.

The NMPC's per-stage references ``x_des = [theta_ref, 0, a_eq(theta_ref)]`` and ``u_des = a_eq`` are computed
once for the whole run (root finding per distinct angle), so a control step only takes views.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ..defaults import HORIZON
from ..errors import InputError
from ..model import KneeModel

__all__ = ["ReferenceSchedule", "ReferenceTrajectory"]


@dataclass(frozen=True)
class ReferenceSchedule:
    """Piecewise-constant knee-angle reference.

    Parameters
    ----------
    segments : sequence of (t_start, angle)
        Start time [s] and angle [rad] of each segment, in increasing time; ``angle=None`` means no regulation
        (stimulation off), as before t = 5 s in the chapter. The first segment must start at 0.
    """

    segments: tuple[tuple[float, float | None], ...]

    def __post_init__(self) -> None:
        segs = tuple((float(t), None if a is None else float(a)) for t, a in self.segments)
        if not segs:
            raise InputError("a reference schedule needs at least one segment")
        if segs[0][0] != 0.0:
            raise InputError(f"the first reference segment must start at t = 0 s, got {segs[0][0]}")
        for (t0, _), (t1, _) in zip(segs, segs[1:]):
            if not t1 > t0:
                raise InputError(f"reference segment start times must increase, got {t0} then {t1}")
        for t, a in segs:
            if a is not None and not math.isfinite(a):
                raise InputError(f"reference angle at t = {t} s must be finite")
        object.__setattr__(self, "segments", segs)

    @classmethod
    def from_degrees(cls, segments: Sequence[tuple[float, float | None]]) -> ReferenceSchedule:
        """Build from ``(t_start [s], angle [deg] or None)`` pairs.

        Parameters
        ----------
        segments : sequence of (t_start, angle)
            Start time [s] and knee flexion angle [deg] (0 = full extension) of each segment, in increasing
            time from 0; ``angle=None``: no regulation. The angles are stored in rad.
        """
        return cls(tuple((t, None if a is None else math.radians(a)) for t, a in segments))

    def angle(self, t: float) -> float:
        """Reference angle at time ``t`` [rad], NaN where regulation is off.

        Parameters
        ----------
        t : float
            Time since the start of the run [s]; the segment that started last at or before it applies.
        """
        value: float | None = None
        for t0, a in self.segments:
            if t >= t0:
                value = a
            else:
                break
        return math.nan if value is None else value


class ReferenceTrajectory:
    """A reference sampled on the control grid ``t_k = k dt``, for ``k`` from 0 to ``n_steps + horizon``.

    Parameters
    ----------
    model : KneeModel
        Model giving the equilibrium activation of each angle (raises ``UnreachableAngleError`` for an
        angle the muscle cannot hold).
    reference : ReferenceSchedule or callable
        The schedule, or a function ``t -> angle [rad]`` (NaN = off).
    dt : float
        Control period [s].
    n_steps : int
        Number of control steps of the run.
    horizon : int
        Stages beyond the last step to provide; the last active reference is held beyond the run.
    """

    def __init__(
        self,
        model: KneeModel,
        reference: ReferenceSchedule | Callable[[float], float],
        dt: float,
        n_steps: int,
        horizon: int = HORIZON,
    ) -> None:
        fn = reference.angle if isinstance(reference, ReferenceSchedule) else reference
        K = int(n_steps) + int(horizon) + 1
        self.dt = float(dt)
        self.n_steps = int(n_steps)
        self.horizon = int(horizon)
        self.t = np.arange(K) * self.dt
        theta = np.array([fn(t) for t in self.t[: self.n_steps + 1]], dtype=float)
        theta = np.concatenate([theta, np.full(K - len(theta), np.nan)])
        self.active = ~np.isnan(theta)
        self.active[self.n_steps + 1 :] = False
        # hold the last active value forward (beyond the run, and the horizon of the last steps)
        last = math.nan
        for k in range(K):
            if np.isnan(theta[k]) and k > self.n_steps:
                theta[k] = last
            elif not np.isnan(theta[k]):
                last = theta[k]
        self.theta = theta
        cache: dict[float, float] = {}
        a_eq = np.zeros(K)
        for k in range(K):
            th = theta[k]
            if not np.isnan(th):
                if th not in cache:
                    cache[th] = model.equilibrium(th)[0]
                a_eq[k] = cache[th]
        self.a_eq = a_eq
        self.xdes = np.zeros((K, 3))
        self.xdes[:, 0] = np.nan_to_num(theta, nan=0.0)
        self.xdes[:, 2] = a_eq
        self.udes = a_eq.copy()
        self.angles = sorted(cache)

    def window(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Views ``(xdes (N+1, 3), udes (N+1,))`` for the horizon starting at step ``k``.

        Parameters
        ----------
        k : int
            Control step (sample index, time ``k dt``), from 0 to ``n_steps``; the window has ``horizon + 1``
            stages.
        """
        return self.xdes[k : k + self.horizon + 1], self.udes[k : k + self.horizon + 1]

    def is_active(self, k: int) -> bool:
        """Whether regulation is on at step ``k``.

        Parameters
        ----------
        k : int
            Control step (sample index, time ``k dt``); False beyond ``n_steps``.
        """
        return bool(self.active[k])
