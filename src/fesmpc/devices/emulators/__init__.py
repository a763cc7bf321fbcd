"""Device emulators on pseudo-terminals, for testing the stimulator drivers without hardware.

Each emulator opens a pty pair and speaks a device's real bytes on it, written from the public protocol
descriptions, independently of the drivers: :class:`~fesmpc.devices.emulators.rehastim2.RehaStim2Emulator`
(Hasomed RehaStim 2, ScienceMode2) and :class:`~fesmpc.devices.emulators.p24.P24Emulator` (Hasomed P24,
ScienceMode4 mid level). A driver opens :attr:`~fesmpc.devices.emulators.pty_device.PtyDevice.port` as its
serial port. The emulators keep the device's watchdog, deliver current at the pulse period (``on_pulse`` couples
them to a simulated leg), record every frame received with its arrival time, and show injected faults
(:class:`~fesmpc.devices.emulators.faults.FaultSpec`) on the wire as the devices would.
"""

from .faults import FaultSpec
from .p24 import P24Emulator
from .pty_device import PtyDevice, ReceivedFrame, SentFrame
from .rehastim2 import RehaStim2Emulator

__all__ = ["FaultSpec", "P24Emulator", "PtyDevice", "ReceivedFrame", "RehaStim2Emulator", "SentFrame"]
