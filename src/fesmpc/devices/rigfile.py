"""Rig files: which stimulator and sensors a lab's rig has, validated field by field.

A rig file is TOML::

    [stimulator]
    device = "rehastim2"        # or "p24"
    port = "/dev/ttyUSB0"
    channel = 1                 # or channels = [1, 2]
    pulse_width_us = 300
    frequency_hz = 33
    current_limit_mA = 80       # optional: the rig's own hard limit (the participant's applies as well)

    [angle]
    device = "serial-encoder"   # or "lsl", "nidaq"
    port = "/dev/ttyACM0"
    counts_per_rev = 4000
    offset_deg = 90.0           # knee angle at count 0
    invert = false

    [torque]                    # optional: "lsl", "nidaq", or "serial-encoder" (the encoder line's torque field)
    device = "lsl"
    stream = "KneeTorque"

    [realtime]                  # optional
    priority = true             # SCHED_FIFO, pinned core, locked memory (what could not be had is reported)
    cpu = 1
    fifo_priority = 50

An unknown key, a missing port, a pulse width, frequency or current limit outside the device's range are
errors that name the field and the allowed range. Only ``fesmpc stim-check`` may use a file with just the
``[stimulator]`` table; a session needs ``[angle]`` too.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, model_validator

from ..errors import InputError
from ..model.validation import StrictModel, read_toml, validated
from .base import DeviceLimits, StimulationSettings
from .sciencemode2 import LIMITS as REHASTIM2_LIMITS
from .sciencemode4_limits import LIMITS as P24_LIMITS

__all__ = ["RigFile", "RigFileError", "DEVICE_LIMITS", "DeviceLimits", "load_rig_file", "rig_file_from_dict"]


class RigFileError(InputError):
    """A rig file is missing, unreadable or invalid; the message names the file and the field."""


#: The stimulators fesmpc drives, each with the limits its driver declares (and checks again itself).
DEVICE_LIMITS: dict[str, DeviceLimits] = {"rehastim2": REHASTIM2_LIMITS, "p24": P24_LIMITS}


def _port() -> Any:
    return Field(min_length=1, max_length=256)


class StimulatorSection(StrictModel):
    """The ``[stimulator]`` table."""

    device: Literal["rehastim2", "p24"]
    port: str = _port()
    channel: int | None = Field(default=None, ge=1, le=8)
    channels: list[int] | None = Field(default=None, min_length=1, max_length=8)
    pulse_width_us: float = Field(allow_inf_nan=False)
    frequency_hz: float = Field(allow_inf_nan=False)
    current_limit_mA: float | None = Field(default=None, gt=0, allow_inf_nan=False)

    @model_validator(mode="after")
    def _within_the_device(self) -> StimulatorSection:
        if (self.channel is None) == (self.channels is None):
            raise ValueError("give exactly one of `channel` (one number) or `channels` (a list)")
        lim = DEVICE_LIMITS[self.device]
        limit = lim.current_max_mA if self.current_limit_mA is None else self.current_limit_mA
        # the driver's own check (InputError is a ValueError: its "`field` must ..." names the field)
        lim.check(StimulationSettings(self.channel_list, self.pulse_width_us, self.frequency_hz, limit))
        return self

    @property
    def channel_list(self) -> tuple[int, ...]:
        """The channels, counting from 1."""
        return (self.channel,) if self.channel is not None else tuple(self.channels or ())

    @property
    def limit_mA(self) -> float:
        """The rig's hard limit [mA]: ``current_limit_mA`` if given, else the device's maximum."""
        lim = DEVICE_LIMITS[self.device].current_max_mA
        return lim if self.current_limit_mA is None else min(lim, self.current_limit_mA)


class SensorSection(StrictModel):
    """An ``[angle]`` or ``[torque]`` table (the fields that apply depend on ``device``)."""

    device: Literal["serial-encoder", "lsl", "nidaq"]
    # serial encoder
    port: str | None = Field(default=None, min_length=1, max_length=256)
    baud: int = Field(default=115200, ge=9600, le=12_000_000)
    counts_per_rev: int | None = Field(default=None, ge=4, le=10_000_000)
    offset_deg: float = Field(default=0.0, ge=-360.0, le=360.0, allow_inf_nan=False)
    invert: bool = False
    Nm_per_count: float | None = Field(default=None, allow_inf_nan=False)  # the encoder line's torque field
    offset_counts: float = Field(default=0.0, allow_inf_nan=False)
    # LSL
    stream: str | None = Field(default=None, min_length=1, max_length=256)
    channel: int = Field(default=0, ge=0, le=1023)
    unit: Literal["deg", "rad", "Nm"] | None = None
    timeout_s: float = Field(default=5.0, gt=0, le=60, allow_inf_nan=False)
    # NI-DAQmx
    physical_channel: str | None = Field(default=None, min_length=1, max_length=256)
    kind: Literal["encoder", "analog"] | None = None
    pulses_per_rev: int | None = Field(default=None, ge=1, le=10_000_000)
    volts_per_deg: float | None = Field(default=None, allow_inf_nan=False)
    Nm_per_volt: float | None = Field(default=None, allow_inf_nan=False)
    offset_v: float = Field(default=0.0, ge=-100.0, le=100.0, allow_inf_nan=False)
    sample_rate_hz: float = Field(default=1000.0, ge=100.0, le=100_000.0, allow_inf_nan=False)
    stale_after_s: float = Field(default=0.05, gt=0.0, le=1.0, allow_inf_nan=False)

    @model_validator(mode="after")
    def _fields_of_the_device(self) -> SensorSection:
        # (a serial encoder's port is checked by the file: a torque field on the angle's encoder has none)
        need = {"serial-encoder": (), "lsl": ("stream",), "nidaq": ("physical_channel", "kind")}[self.device]
        for name in need:
            if getattr(self, name) is None:
                raise ValueError(f"`{name}` is required for device {self.device!r}")
        return self


class RealtimeSection(StrictModel):
    """The ``[realtime]`` table."""

    priority: bool = False
    cpu: int | None = Field(default=None, ge=0, le=1023)
    fifo_priority: int = Field(default=50, ge=1, le=99)


class _RigFileModel(StrictModel):
    stimulator: StimulatorSection
    angle: SensorSection | None = None
    torque: SensorSection | None = None
    realtime: RealtimeSection = Field(default_factory=RealtimeSection)

    @model_validator(mode="after")
    def _sensor_fields(self) -> _RigFileModel:
        if self.angle is not None:
            a = self.angle
            if a.device == "serial-encoder" and a.port is None:
                raise ValueError("`angle.port` is required for a serial encoder")
            if a.device == "serial-encoder" and a.counts_per_rev is None:
                raise ValueError("`angle.counts_per_rev` is required for a serial encoder")
            if a.device == "lsl" and a.unit not in ("deg", "rad"):
                raise ValueError("`angle.unit` must be 'deg' or 'rad' for an LSL angle stream")
            if a.device == "nidaq" and a.kind == "encoder" and a.pulses_per_rev is None:
                raise ValueError("`angle.pulses_per_rev` is required for an NI-DAQmx encoder")
            if a.device == "nidaq" and a.kind == "analog" and not a.volts_per_deg:
                raise ValueError("`angle.volts_per_deg` (non-zero) is required for an NI-DAQmx potentiometer")
        if self.torque is not None:
            t = self.torque
            if t.device == "lsl" and t.unit not in (None, "Nm"):
                raise ValueError("`torque.unit` must be 'Nm' for an LSL torque stream")
            if t.device == "nidaq" and (t.kind != "analog" or not t.Nm_per_volt):
                raise ValueError('a torque cell on NI-DAQmx needs `kind = "analog"` and a non-zero `Nm_per_volt`')
            if t.device == "serial-encoder" and (self.angle is None or self.angle.device != "serial-encoder"):
                raise ValueError(
                    '`torque.device = "serial-encoder"` reads the torque field of the angle\'s '
                    'serial encoder: `angle.device` must be "serial-encoder" too'
                )
            if t.device == "serial-encoder" and not t.Nm_per_count:
                raise ValueError("`torque.Nm_per_count` (non-zero) is required for the serial encoder's torque field")
        return self


@dataclass(frozen=True)
class RigFile:
    """A validated rig file.

    Attributes
    ----------
    stimulator : StimulatorSection
        The stimulator and its settings.
    angle : SensorSection or None
        The angle sensor (required for a session, not for ``stim-check``).
    torque : SensorSection or None
        The torque sensor, if the rig has one.
    realtime : RealtimeSection
        Real-time priority settings.
    source : str
        Where the file came from.
    """

    stimulator: StimulatorSection
    angle: SensorSection | None
    torque: SensorSection | None
    realtime: RealtimeSection
    source: str

    def require_angle(self) -> SensorSection:
        """The ``[angle]`` table, or a :class:`RigFileError` saying that a session needs one."""
        if self.angle is None:
            raise RigFileError(
                f"invalid rig file {self.source}:\n  field `angle`: missing required table "
                "(a session needs an angle sensor; only stim-check runs without one)"
            )
        return self.angle

    def current_limit_mA(self, participant_limit_mA: float) -> float:
        """The hard limit of a session [mA]: the stricter of the participant's and the rig's.

        Parameters
        ----------
        participant_limit_mA : float
            The participant's hard limit ``I_max_mA`` [mA].
        """
        return min(float(participant_limit_mA), self.stimulator.limit_mA)


def rig_file_from_dict(data: dict[str, Any], source: str = "<dict>") -> RigFile:
    """Validate a parsed rig file.

    Parameters
    ----------
    data : dict
        The parsed TOML.
    source : str
        Where it came from (for messages).
    """
    m = validated(_RigFileModel, data, "rig", source, RigFileError)
    return RigFile(m.stimulator, m.angle, m.torque, m.realtime, source)


def load_rig_file(path: str | Path) -> RigFile:
    """Read and validate a rig file.

    Parameters
    ----------
    path : str or Path
        The TOML file.
    """
    p = Path(path)
    return rig_file_from_dict(read_toml(p, "rig", RigFileError), str(p))
