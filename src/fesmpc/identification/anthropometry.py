"""The shank–foot segment's mass, centre of mass and inertia: measured, or from body mass and shank length.

These three are not identifiable from kinematics alone (every passive torque scales with them), so they are
inputs to the fit. Without measurements they come from Winter's anthropometric table (D. A. Winter,
*Biomechanics and Motor Control of Human Movement*, 4th ed., Wiley 2009, Table 4.1, segment "leg and foot",
femoral condyles to medial malleolus): mass 0.061 of body mass, centre of mass at 0.606 of the segment length
from the knee, radius of gyration about the knee 0.735 of the segment length.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..errors import InputError

__all__ = ["SegmentInputs", "winter_segment", "WINTER_LEG_FOOT"]

#: Winter (2009) Table 4.1, leg and foot: (mass / body mass, centre of mass / length from the knee,
#: radius of gyration about the knee / length).
WINTER_LEG_FOOT: tuple[float, float, float] = (0.061, 0.606, 0.735)


@dataclass(frozen=True)
class SegmentInputs:
    """The segment's inertial parameters given to the fit (not fitted).

    Attributes
    ----------
    m : float
        Mass of shank and foot [kg].
    l : float
        Distance from the knee axis to their centre of mass [m].
    J : float
        Moment of inertia about the knee axis [kg m^2].
    source : str
        Where they came from (measured, a table, a template file).
    """

    m: float
    l: float
    J: float
    source: str = "given"

    def __post_init__(self) -> None:
        for name, lo, hi, unit in (("m", 0.5, 20.0, "kg"), ("l", 0.05, 0.6, "m"), ("J", 0.01, 3.0, "kg m^2")):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                raise InputError(f"segment input `{name}` must be in [{lo}, {hi}] {unit}, got {v!r}")
        if self.J < self.m * self.l**2:
            raise InputError(
                f"segment inertia J = {self.J:g} kg m^2 is below m l^2 = {self.m * self.l**2:.4g} "
                "kg m^2, which no rigid body about the knee can have"
            )


def winter_segment(body_mass_kg: float, shank_length_m: float) -> SegmentInputs:
    """Segment inputs from body mass and shank length (knee axis to medial malleolus), by Winter's table.

    Parameters
    ----------
    body_mass_kg : float
        Body mass [kg], in [20, 250].
    shank_length_m : float
        Shank length [m], in [0.2, 0.7].
    """
    if not (math.isfinite(body_mass_kg) and 20.0 <= body_mass_kg <= 250.0):
        raise InputError(f"`body_mass_kg` must be in [20, 250] kg, got {body_mass_kg!r}")
    if not (math.isfinite(shank_length_m) and 0.2 <= shank_length_m <= 0.7):
        raise InputError(f"`shank_length_m` must be in [0.2, 0.7] m, got {shank_length_m!r}")
    fm, fc, fr = WINTER_LEG_FOOT
    m = fm * body_mass_kg
    try:
        return SegmentInputs(
            m=m,
            l=fc * shank_length_m,
            J=m * (fr * shank_length_m) ** 2,
            source=f"Winter (2009) Table 4.1 from body mass {body_mass_kg:g} kg, shank {shank_length_m:g} m",
        )
    except InputError as err:
        raise InputError(
            f"`body_mass_kg` = {body_mass_kg:g} kg with `shank_length_m` = {shank_length_m:g} m give "
            f"a segment outside what the fit accepts ({err}); measure the segment and give it directly "
            "(--mass-kg, --com-m, --inertia-kgm2)"
        ) from None
