"""Physical parameters of the knee–quadriceps model and their packing into a flat vector.

Everything here is in SI units and radians. The compiled kernels read parameters from a flat float64
vector (numba freezes globals at compile time, so parameters are always arguments); ``PARAM_NAMES`` fixes
its layout and :meth:`KneeParams.vector` builds it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from ..errors import InputError

__all__ = ["PARAM_NAMES", "PARAM_INDEX", "KneeParams", "LB_TO_KG", "G_EARTH"]

G_EARTH = 9.81
LB_TO_KG = 0.45359237

#: Layout of the parameter vector shared by the symbolic model, the generated kernels and the solver.
PARAM_NAMES: tuple[str, ...] = (
    "J",
    "m",
    "l",
    "k1",
    "k2",
    "k3",
    "B1",
    "B2",
    "B3",
    "Fmax",
    "theta_opt",
    "w",
    "Ta",
    "r0",
    "r1",
    "r2",
    "c1",
    "c2",
    "g",
    "m_load",
    "L_load",
    "tau_d",
    "mu",
    "mu_min",
    "fat_rate",
    "rec_rate",
)
PARAM_INDEX: dict[str, int] = {name: i for i, name in enumerate(PARAM_NAMES)}


@dataclass(frozen=True)
class KneeParams:
    """Parameters of one leg (shank, foot and quadriceps) on a leg-extension machine.

    Parameters
    ----------
    J : float
        Moment of inertia of shank and foot about the knee axis [kg m^2].
    m : float
        Mass of shank and foot [kg].
    l : float
        Distance from the knee axis to the centre of mass of shank and foot [m].
    k1, k2, k3 : float
        Passive elastic moment ``-k1 exp(-k2 theta) (theta - k3)``: [N m], [1/rad], [rad].
    B1, B2, B3 : float
        Passive viscous moment ``-B1 tanh(B2 omega) - B3 omega``: [N m], [s/rad], [N m s/rad].
    Fmax : float
        Maximal isometric force of the quadriceps [N].
    theta_opt : float
        Knee angle of optimal fibre length (force-length peak) [rad].
    w : float
        Width of the force-length curve [rad].
    Ta : float
        Activation time constant [s].
    r0, r1, r2 : float
        Moment-arm polynomial ``r0 + r1 theta + r2 theta^2``: [m], [m/rad], [m/rad^2].
    c1, c2 : float
        Force-velocity factor ``1 + c1 tanh(c2 omega)``: [-], [s/rad].
    g : float
        Gravitational acceleration [m/s^2].
    m_load : float
        Mass added to the machine arm [kg] (0 = no load).
    L_load : float
        Distance of the added mass from the knee axis [m].
    mu_min : float
        Fitness of a fully fatigued muscle, in (0, 1] [-].
    T_fat : float
        Fatigue time constant [s].
    T_rec : float
        Recovery time constant [s].
    """

    J: float
    m: float
    l: float
    k1: float
    k2: float
    k3: float
    B1: float
    B2: float
    B3: float
    Fmax: float
    theta_opt: float
    w: float
    Ta: float
    r0: float = 0.040
    r1: float = 0.012
    r2: float = -0.010
    c1: float = 0.3
    c2: float = 2.0
    g: float = G_EARTH
    m_load: float = 0.0
    L_load: float = 0.35
    mu_min: float = 0.2
    T_fat: float = 90.0
    T_rec: float = 50.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise InputError(f"KneeParams.{f.name} must be a finite number, got {value!r}")
        positive = ("J", "m", "l", "k2", "Fmax", "w", "Ta", "g", "L_load", "T_fat", "T_rec")
        for name in positive:
            if getattr(self, name) <= 0:
                raise InputError(f"KneeParams.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("k1", "B1", "B2", "B3", "m_load", "c2"):
            if getattr(self, name) < 0:
                raise InputError(f"KneeParams.{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0.0 <= self.c1 < 1.0:
            raise InputError(f"KneeParams.c1 must be in [0, 1), got {self.c1!r}")
        if not 0.0 < self.mu_min <= 1.0:
            raise InputError(f"KneeParams.mu_min must be in (0, 1], got {self.mu_min!r}")

    @property
    def inertia_total(self) -> float:
        """Inertia of leg plus added load about the knee axis [kg m^2]."""
        return self.J + self.m_load * self.L_load**2

    def with_load(self, m_load: float, L_load: float | None = None) -> KneeParams:
        """Return a copy with mass ``m_load`` [kg] added at ``L_load`` [m] (default: keep ``L_load``).

        Parameters
        ----------
        m_load : float
            Mass on the machine arm [kg] (0 = no load); it replaces the current ``m_load``, it is not added to it.
        L_load : float, optional
            Distance of the mass from the knee axis [m]; None keeps the current ``L_load``.
        """
        return replace(self, m_load=float(m_load), L_load=self.L_load if L_load is None else float(L_load))

    def vector(self, *, tau_d: float = 0.0, mu: float = 1.0, fatigue: bool = False) -> np.ndarray:
        """Pack into the flat parameter vector of ``PARAM_NAMES``.

        Parameters
        ----------
        tau_d : float
            External disturbance torque, positive in the flexion direction [N m].
        mu : float
            Muscle fitness used by the 3-state model (1 = fresh) [-].
        fatigue : bool
            Whether the fatigue state of the 4-state model evolves (rates 1/T_fat, 1/T_rec) or stays put.
        """
        values = {f.name: float(getattr(self, f.name)) for f in fields(self)}
        values["tau_d"] = float(tau_d)
        values["mu"] = float(mu)
        values["fat_rate"] = 1.0 / self.T_fat if fatigue else 0.0
        values["rec_rate"] = 1.0 / self.T_rec if fatigue else 0.0
        return np.array([values[name] for name in PARAM_NAMES], dtype=np.float64)
