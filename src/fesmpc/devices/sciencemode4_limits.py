"""What the P24 can do over ScienceMode4's mid level, declared apart from its driver
(:mod:`fesmpc.devices.sciencemode4` needs the ``science-mode-4`` package), so that a rig file is checked with
the driver's own limits on a machine without it."""

from __future__ import annotations

from .base import DeviceLimits

__all__ = ["LIMITS"]

#: The P24 (ScienceMode4 mid level): 8 channels; each phase of the biphasic pulse a pulse point of 1-4095 us in
#: whole microseconds (12 bits), both phases within the period, which the device takes in whole milliseconds;
#: 0.5-2000 Hz; 0-130 mA in 0.5 mA steps.
LIMITS = DeviceLimits(
    name="P24",
    pulse_width_us=(1.0, 4095.0),
    pulse_width_step_us=1.0,
    frequency_hz=(0.5, 2000.0),
    current_max_mA=130.0,
    current_step_mA=0.5,
    channels=(1, 8),
    pulse_within_period=True,
)
