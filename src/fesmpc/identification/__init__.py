"""Identification of a new participant: the test battery, loading its data, fitting the model with
uncertainties, and writing the participant file.

- :mod:`~fesmpc.identification.battery`: ``fesmpc collect-id``, the six tests in order;
- :mod:`~fesmpc.identification.data`: a battery's trial folders, checked;
- :mod:`~fesmpc.identification.anthropometry`: segment mass, centre of mass and inertia from body mass and
  shank length (Winter's table);
- :mod:`~fesmpc.identification.predict`: the model's prediction of a test, with the package's kernels;
- :mod:`~fesmpc.identification.fit`: the staged least-squares fit, standard errors, identifiability;
- :mod:`~fesmpc.identification.result`: the fitted participant and its file.
"""

from .anthropometry import SegmentInputs, winter_segment
from .data import BatteryData, BatteryDataError, TestData, load_battery
from .fit import FitOptions, identify
from .result import IdentificationResult, ParameterEstimate

__all__ = [
    "SegmentInputs",
    "winter_segment",
    "BatteryData",
    "BatteryDataError",
    "TestData",
    "load_battery",
    "FitOptions",
    "identify",
    "IdentificationResult",
    "ParameterEstimate",
]
