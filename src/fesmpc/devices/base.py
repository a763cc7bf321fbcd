"""What every stimulator and sensor driver offers, and the faults they report.

A stimulator driver is split in two:

* a :class:`StimulatorProtocol` speaks one device's bytes on an open port. Its methods block (each waits for
  the device's acknowledgement, with a deadline) and are only ever called from one thread;
* :class:`~fesmpc.devices.stimulator_io.StimulatorIO` owns that thread. The 100 Hz loop hands it the latest
  current ("latest wins") and never waits; the thread sends only changes, at most once per stimulation
  period, keeps the device's watchdog fed, and turns every error into a :class:`DeviceFault` that the loop
  sees at its next read or write (stimulation is already being stopped by then).

A sensor is a :class:`Sensor`: ``read()`` returns the newest :class:`SensorSample` at once, never blocking;
the hardware rig and the safety supervisor apply the same checks to every sensor as to any rig reading
(stale, missing, NaN, implausible jumps, sequence gaps).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

from ..errors import FesmpcError, InputError

__all__ = [
    "DeviceLimits",
    "DeviceError",
    "DeviceFault",
    "DeviceFaultError",
    "FAULT_KINDS",
    "StimulatorProtocol",
    "StimulationSettings",
    "Sensor",
    "SensorBase",
    "SensorSample",
    "quantise_current",
]

#: The kinds of :class:`DeviceFault`, each a reason the session stops.
FAULT_KINDS: tuple[str, ...] = (
    "no_ack",  # an acknowledgement did not arrive within its deadline (a silent or unplugged device)
    "error_ack",  # the device refused a command (transfer, parameter, wrong mode, busy)
    "electrode",  # electrode error (disconnected, high impedance) on a channel
    "emergency_switch",  # the emergency switch was pressed (or is not connected)
    "module",  # stimulation module error
    "low_current",  # the device could not deliver the current (P24 channel state)
    "pulse_timeout",  # the device's pulse generation timed out (P24 channel state)
    "port",  # the serial port failed (unplugged, I/O error)
    "protocol",  # bytes that are not a valid frame where one was required
)


class DeviceError(FesmpcError):
    """A device could not be opened, configured or driven (the message names the device and what failed)."""


@dataclass(frozen=True)
class DeviceFault:
    """A fault a driver reports: stimulation must stop at once.

    Attributes
    ----------
    kind : str
        One of :data:`FAULT_KINDS`.
    detail : str
        Human-readable reason, naming the device and the channel (e.g. "electrode error on channel 1").
    channel : int or None
        The channel concerned (counting from 1, as in the rig file), if any.
    t_s : float
        When the driver noticed it (monotonic clock) [s].
    """

    kind: str
    detail: str
    channel: int | None = None
    t_s: float = math.nan

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"unknown device fault kind {self.kind!r}; one of {', '.join(FAULT_KINDS)}")


@dataclass(frozen=True)
class StimulationSettings:
    """What a stimulator is configured with before a session.

    Attributes
    ----------
    channels : tuple of int
        Channels to stimulate, counting from 1 (as printed on the device).
    pulse_width_us : float
        Width of each pulse (of each phase for a biphasic pulse) [us].
    frequency_hz : float
        Pulse frequency [Hz]; the stimulator's own period is ``1 / frequency_hz`` (rounded as the device does).
    current_limit_mA : float
        Hard limit [mA]: no command above it is ever sent (the participant's limit, and never above the
        device's maximum).
    """

    channels: tuple[int, ...]
    pulse_width_us: float
    frequency_hz: float
    current_limit_mA: float


@dataclass(frozen=True)
class DeviceLimits:
    """What a stimulator can do, declared once by its driver (from its protocol description) and checked both
    by the rig file, before anything is opened, and by the driver itself before it sends a setting.

    Attributes
    ----------
    name : str
        The device's name in messages.
    pulse_width_us : (float, float)
        Allowed pulse width (of each phase of a biphasic pulse) [us].
    pulse_width_step_us : float
        The device's pulse-width resolution [us]: a width that is not a whole number of steps is refused.
    frequency_hz : (float, float)
        Allowed pulse frequency [Hz].
    current_max_mA : float
        Largest current the device delivers [mA].
    current_step_mA : float
        The device's current resolution [mA] (a command is rounded down to it, see :func:`quantise_current`).
    channels : (int, int)
        Channel numbers, counting from 1.
    channels_increasing : bool
        Whether the device needs its channel list in increasing order.
    pulse_within_period : bool
        Whether both phases of a pulse must fit in one stimulation period rounded to whole milliseconds
        (the P24's mid level).
    """

    name: str
    pulse_width_us: tuple[float, float]
    pulse_width_step_us: float
    frequency_hz: tuple[float, float]
    current_max_mA: float
    current_step_mA: float
    channels: tuple[int, int]
    channels_increasing: bool = False
    pulse_within_period: bool = False

    def check(self, settings: StimulationSettings) -> None:
        """Raise :class:`~fesmpc.errors.InputError` naming the first setting outside what the device can do.

        Parameters
        ----------
        settings : StimulationSettings
            Channels, pulse width, frequency and current limit of a session.
        """
        self.check_channels(settings.channels)
        self.check_pulse_width(settings.pulse_width_us)
        f = settings.frequency_hz
        lo, hi = self.frequency_hz
        if not (_is_number(f) and lo <= f <= hi):
            raise InputError(f"`frequency_hz` must be in [{lo:.4g}, {hi:.4g}] Hz for the {self.name}, got {f!r}")
        limit = settings.current_limit_mA
        if not (_is_number(limit) and 0.0 < limit <= self.current_max_mA):
            raise InputError(
                f"`current_limit_mA` must be at most the {self.name}'s {self.current_max_mA:g} mA, in "
                f"(0, {self.current_max_mA:g}] mA, got {limit!r}"
            )
        if self.pulse_within_period:
            period_ms = max(1, math.floor(1000.0 / f + 0.5))
            if 2 * settings.pulse_width_us > 1000 * period_ms:
                raise InputError(
                    f"`pulse_width_us` must be in [{self.pulse_width_us[0]:g}, {500 * period_ms}] us at "
                    f"`frequency_hz` {f:g} Hz: both phases ({2 * settings.pulse_width_us:g} us) must fit in the "
                    f"{self.name}'s period ({period_ms} ms), got {settings.pulse_width_us!r}"
                )

    def check_channels(self, channels: tuple[int, ...]) -> None:
        """Raise :class:`~fesmpc.errors.InputError` unless ``channels`` are distinct channel numbers of the
        device (in increasing order where it needs them).

        Parameters
        ----------
        channels : tuple of int
            Channels, counting from 1.
        """
        lo, hi = self.channels
        chans = tuple(channels) if isinstance(channels, tuple | list) else ()
        if (
            not chans
            or any(isinstance(c, bool) or not isinstance(c, int) or not lo <= c <= hi for c in chans)
            or len(set(chans)) != len(chans)
        ):
            raise InputError(
                f"`channels` must be distinct channel numbers in [{lo}, {hi}] for the {self.name}, got {channels!r}"
            )
        if self.channels_increasing and list(chans) != sorted(chans):
            raise InputError(f"`channels` must be in increasing order for the {self.name}, got {list(chans)}")

    def check_pulse_width(self, pulse_width_us: float) -> None:
        """Raise :class:`~fesmpc.errors.InputError` unless the width is in range and a whole number of the
        device's steps.

        Parameters
        ----------
        pulse_width_us : float
            Width of each phase [us].
        """
        lo, hi = self.pulse_width_us
        if not (_is_number(pulse_width_us) and lo <= pulse_width_us <= hi):
            raise InputError(
                f"`pulse_width_us` must be in [{lo:g}, {hi:g}] us for the {self.name}, got {pulse_width_us!r}"
            )
        steps = pulse_width_us / self.pulse_width_step_us
        if abs(steps - round(steps)) > 1e-9:
            what = (
                "a whole number of microseconds"
                if self.pulse_width_step_us == 1.0
                else (f"a multiple of {self.pulse_width_step_us:g} us")
            )
            raise InputError(
                f"`pulse_width_us` must be {what} in [{lo:g}, {hi:g}] us for the {self.name} (its resolution), "
                f"got {pulse_width_us!r}"
            )


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def quantise_current(current_mA: float, step_mA: float, limit_mA: float) -> float:
    """The current a device with ``step_mA`` resolution delivers for a command: rounded down to a step, never
    up, and never above ``limit_mA`` (itself rounded down to a step).

    Parameters
    ----------
    current_mA : float
        Requested current [mA] (>= 0; NaN or negative is 0: stimulation off).
    step_mA : float
        The device's current resolution [mA] (RehaStim 2: 2; P24: 0.5).
    limit_mA : float
        Hard limit [mA].

    Returns
    -------
    float
        The current to send [mA], a whole number of steps in ``[0, floor(limit / step) * step]``.
    """
    if not (math.isfinite(limit_mA) and limit_mA >= 0.0 and math.isfinite(step_mA) and step_mA > 0.0):
        raise InputError(
            f"the current limit must be finite and >= 0 mA and the step > 0 mA, got limit "
            f"{limit_mA!r}, step {step_mA!r}"
        )
    if not (math.isfinite(current_mA) and current_mA > 0.0):
        return 0.0
    cap = math.floor(limit_mA / step_mA + 1e-9) * step_mA
    if cap > limit_mA:  # the tolerance for a limit a hair below a step must never round it up
        cap -= step_mA
    return math.floor(min(current_mA, cap) / step_mA + 1e-9) * step_mA


@runtime_checkable
class StimulatorProtocol(Protocol):
    """One stimulator's command set on an open port, used from a single thread (blocking, with deadlines).

    Every method raises :class:`DeviceFaultError` on a fault (error acknowledgement, no acknowledgement within
    ``ack_timeout_s``, an error packet from the device, a port error). Implementations:
    :class:`~fesmpc.devices.sciencemode2.RehaStim2`, :class:`~fesmpc.devices.sciencemode4.P24`.
    """

    #: Device name for messages ("RehaStim 2", "P24").
    name: str
    #: Current resolution [mA] (see :func:`quantise_current`).
    current_step_mA: float
    #: Longest gap the device's watchdog tolerates between packets [s] (RehaStim 2: 1.2; P24: 2).
    watchdog_s: float
    #: Deadline for each acknowledgement [s].
    ack_timeout_s: float
    #: What the device can do (checked by the rig file and by :meth:`initialise`).
    limits: DeviceLimits

    @property
    def last_write_s(self) -> float:
        """When the last frame's last byte was handed to the port (monotonic clock) [s]; NaN before any."""
        ...

    def initialise(self, settings: StimulationSettings) -> float:
        """Bring the device from power-on (or after a stop) to ready, configured with ``settings``, current
        zero; returns the stimulation period actually in force [s]."""

    def update(self, currents_mA: tuple[float, ...]) -> None:
        """Set the current of each configured channel [mA] (already quantised and limited)."""

    def keep_alive(self) -> None:
        """Feed the device's watchdog and collect its state (raises on a reported fault)."""

    def poll(self) -> None:
        """Read whatever the device sent unasked (e.g. a StimulationError) without waiting; raise on a fault."""

    def stop(self) -> None:
        """Stop all stimulation and wait for the acknowledgement (raises if none comes in time)."""

    def close(self) -> None:
        """Close the port (after :meth:`stop`)."""


class DeviceFaultError(DeviceError):
    """Raised by a :class:`StimulatorProtocol` method when the device reports or shows a fault.

    Parameters
    ----------
    fault : DeviceFault
        What went wrong.
    """

    def __init__(self, fault: DeviceFault) -> None:
        super().__init__(fault.detail)
        self.fault = fault


@dataclass(frozen=True)
class SensorSample:
    """One reading of a sensor.

    Attributes
    ----------
    value : float
        The measured quantity in SI units: angle [rad] (knee flexion, 0 = full extension) or torque [N m].
    t_device_s : float
        The device's own time stamp of the sample [s] (NaN if it has none).
    t_host_s : float
        When the host received it (monotonic clock) [s].
    seq : int
        The device's sequence number (-1 if it has none).
    fresh : bool
        False if no new sample arrived since the last read (``value`` is then the last one).
    flags : int
        Device flags (0 = ok; meaning per device).
    """

    value: float
    t_device_s: float
    t_host_s: float
    seq: int = -1
    fresh: bool = True
    flags: int = 0


@runtime_checkable
class Sensor(Protocol):
    """A sensor streaming samples (an encoder on a microcontroller, an LSL stream, an NI-DAQmx channel)."""

    #: What it measures: "angle" [rad] or "torque" [N m].
    quantity: str

    def start(self) -> None:
        """Open the device and start acquiring (in a background thread where the device streams)."""

    def read(self) -> SensorSample:
        """The newest sample, at once (``fresh=False`` if nothing new arrived)."""

    def close(self) -> None:
        """Stop acquiring and release the device."""

    def drain_events(self) -> list[dict[str, Any]]:
        """The sensor's incidents since the last call (``kind``, ``detail``, ``t_host_s``), for the log."""


class SensorBase:
    """What a :class:`Sensor` without incidents of its own does: it reports none."""

    def drain_events(self) -> list[dict[str, Any]]:
        """None to report (the sensor whose stream this one reads reports them)."""
        return []
