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

__all__ = ["SegmentInputs", "winter_segment", "segment_inputs", "WINTER_LEG_FOOT"]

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


def segment_inputs(
    mass_kg: float | None = None,
    com_m: float | None = None,
    inertia_kgm2: float | None = None,
    body_mass_kg: float | None = None,
    shank_length_m: float | None = None,
) -> SegmentInputs | None:
    """The segment inputs of a fit, given directly (all three) or from Winter's table (both), or None (the
    template's); either way, not both, and never half of one.

    Parameters
    ----------
    mass_kg, com_m, inertia_kgm2 : float, optional
        Shank-foot mass [kg], knee axis to its centre of mass [m], inertia about the knee [kg m^2].
    body_mass_kg, shank_length_m : float, optional
        Body mass [kg] and knee to medial malleolus [m], for Winter's table.
    """
    direct = (mass_kg, com_m, inertia_kgm2)
    table = (body_mass_kg, shank_length_m)
    if any(v is not None for v in direct) and any(v is not None for v in table):
        raise InputError(
            "give the segment either directly (--mass-kg, --com-m, --inertia-kgm2) or from the "
            "anthropometric table (--body-mass-kg, --shank-length-m), not both"
        )
    if any(v is not None for v in direct):
        if mass_kg is None or com_m is None or inertia_kgm2 is None:
            raise InputError("--mass-kg, --com-m and --inertia-kgm2 go together (all three are needed)")
        return SegmentInputs(mass_kg, com_m, inertia_kgm2, source="given on the command line")
    if any(v is not None for v in table):
        if body_mass_kg is None or shank_length_m is None:
            raise InputError("--body-mass-kg and --shank-length-m go together (Winter's table needs both)")
        return winter_segment(body_mass_kg, shank_length_m)
    return None
