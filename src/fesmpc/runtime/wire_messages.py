"""The messages of the UDP rig protocol (``docs/rig-protocol.md``): its constants, enums, flags and message
types, as plain frozen dataclasses; their encoding is :mod:`fesmpc.runtime.wire`, which re-exports them."""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum, IntFlag

from ..errors import InputError

__all__ = [
    "MAGIC",
    "VERSION",
    "VERSIONS",
    "HEADER",
    "MsgType",
    "ErrorCode",
    "SensorFlag",
    "CommandFlag",
    "ProtocolError",
    "Hello",
    "HelloAck",
    "Sensor",
    "Command",
    "Heartbeat",
    "Error",
    "Message",
]

MAGIC = b"FESM"
#: The version this side speaks: 2 carries the knee motor's torque (COMMAND, SENSOR, HELLO_ACK).
VERSION = 2
#: The versions this side understands: a version-1 peer (stimulation only) is answered in version 1.
VERSIONS: tuple[int, ...] = (1, 2)
#: Header of every datagram: magic, version, type, reserved (0), seq, sender's monotonic time [ns].
HEADER = struct.Struct("<4sBBHIQ")
_U32 = 0xFFFFFFFF
_NAME_BYTES = 32
_MESSAGE_BYTES = 64


class MsgType(IntEnum):
    """Message type (header byte 5)."""

    HELLO = 1
    HELLO_ACK = 2
    SENSOR = 3
    COMMAND = 4
    HEARTBEAT = 5
    ERROR = 6


class ErrorCode(IntEnum):
    """Code of an ERROR datagram."""

    UNSUPPORTED_VERSION = 1
    BUSY = 2
    BAD_COMMAND = 3
    NO_SESSION = 4
    BAD_HELLO = 5
    SHUTDOWN = 6


class SensorFlag(IntFlag):
    """Flags of a SENSOR datagram (state of the interval that ends at the sample)."""

    STIMULATING = 1
    WATCHDOG = 2
    LOCKED = 4
    REJECTED = 8


class CommandFlag(IntFlag):
    """Flags of a COMMAND datagram."""

    STOP = 1
    RELEASE = 2


class ProtocolError(InputError):
    """A datagram that is not a valid message of this protocol.

    Parameters
    ----------
    message : str
        What is wrong, for people [text].
    reason : str
        ``"short"``, ``"magic"``, ``"version"``, ``"type"`` or ``"size"`` [keyword]; kept as an attribute.
    version : int or None
        The header's version byte, where the datagram had one [protocol version]; kept as an attribute.
    msg_type : int or None
        The header's type byte, where the datagram had one [:class:`MsgType` value]; kept as an attribute.
    """

    def __init__(self, message: str, *, reason: str, version: int | None = None, msg_type: int | None = None) -> None:
        super().__init__(message)
        self.reason = reason
        self.version = version
        self.msg_type = msg_type


@dataclass(frozen=True)
class Hello:
    """Controller -> rig: open (or restart) a session. ``0`` means "the rig's default" for both fields.

    Parameters
    ----------
    dt_s : float
        Period the controller runs at [s] (0: accept the rig's).
    watchdog_s : float
        Watchdog the controller asks for [s] (0: the rig's; the rig grants at most its own).
    seq : int
        Header sequence number of the datagram [count, uint32; 0: not sent yet].
    stamp_ns : int
        Sender's monotonic clock when it sent the datagram [ns].
    version : int
        Protocol version of the datagram (a rig answers a session in the version of its HELLO).
    """

    dt_s: float
    watchdog_s: float
    seq: int = 0
    stamp_ns: int = 0
    version: int = VERSION


@dataclass(frozen=True)
class HelloAck:
    """Rig -> controller: session accepted, with the rig's period, current limit and effective watchdog.

    Parameters
    ----------
    dt_s : float
        The rig's tick period [s].
    u_max : float
        Highest stimulation the rig accepts [normalised, in (0, 1]].
    watchdog_s : float
        Watchdog in force for the session [s].
    participant : str
        Name of the rig's participant [text, at most 32 bytes of UTF-8 on the wire].
    seq : int
        Header sequence number of the datagram [count, uint32; 0: not sent yet].
    stamp_ns : int
        Sender's monotonic clock when it sent the datagram [ns].
    tau_max_Nm : float
        Version 2: the largest knee-motor torque the rig accepts either way [N m]; 0: the rig has no motor
        (always 0 in version 1).
    version : int
        Protocol version of the datagram.
    """

    dt_s: float
    u_max: float
    watchdog_s: float
    participant: str
    seq: int = 0
    stamp_ns: int = 0
    tau_max_Nm: float = 0.0
    version: int = VERSION


@dataclass(frozen=True)
class Sensor:
    """Rig -> controller, one per tick: sample ``sample`` taken at rig time ``t_s``.

    ``cmd_seq`` is the header seq of the COMMAND applied over the interval that ends at this sample
    (0: none, i.e. stimulation 0 by default, watchdog or rejection).

    Parameters
    ----------
    sample : int
        Index of the sample (tick) [count, uint32, wraps around].
    t_s : float
        Rig time of the sample [s] (0 at the rig's first session).
    angle_rad : float
        Knee angle [rad].
    torque_Nm : float
        Measured torque [N m].
    cmd_seq : int
        Header seq of the COMMAND applied over the interval ending at this sample [count, uint32; 0: none].
    flags : int
        :class:`SensorFlag` bits [bit set].
    seq : int
        Header sequence number of the datagram [count, uint32; 0: not sent yet].
    stamp_ns : int
        Sender's monotonic clock when it sent the datagram [ns].
    motor_Nm : float
        Version 2: the knee motor's torque applied over the interval ending at the sample [N m] (0 without a
        motor).
    version : int
        Protocol version of the datagram.
    """

    sample: int
    t_s: float
    angle_rad: float
    torque_Nm: float
    cmd_seq: int
    flags: int
    seq: int = 0
    stamp_ns: int = 0
    motor_Nm: float = 0.0
    version: int = VERSION

    @property
    def stimulating(self) -> bool:
        """Stimulation was on over the interval ending at this sample."""
        return bool(self.flags & SensorFlag.STIMULATING)

    @property
    def watchdog_tripped(self) -> bool:
        """The rig's watchdog has forced the stimulation off (commands stopped)."""
        return bool(self.flags & SensorFlag.WATCHDOG)

    @property
    def arm_locked(self) -> bool:
        """The machine arm is locked (isometric test)."""
        return bool(self.flags & SensorFlag.LOCKED)

    @property
    def rejected(self) -> bool:
        """The last COMMAND was rejected (stimulation forced off until the next valid one)."""
        return bool(self.flags & SensorFlag.REJECTED)


@dataclass(frozen=True)
class Command:
    """Controller -> rig: stimulation ``u`` (normalised) answering sample ``sample``.

    Parameters
    ----------
    sample : int
        Index of the sample this command answers [count, uint32].
    u : float
        Stimulation [normalised, in [0, u_max]]; ignored with the STOP flag.
    flags : int
        :class:`CommandFlag` bits [bit set].
    seq : int
        Header sequence number of the datagram [count, uint32; 0: not sent yet].
    stamp_ns : int
        Sender's monotonic clock when it sent the datagram [ns].
    motor_Nm : float
        Version 2: the knee motor's torque [N m] in ``[-tau_max, tau_max]`` (positive extends the knee);
        ignored with the STOP flag (the motor off). Must be 0 in version 1.
    version : int
        Protocol version of the datagram.
    """

    sample: int
    u: float
    flags: int = 0
    seq: int = 0
    stamp_ns: int = 0
    motor_Nm: float = 0.0
    version: int = VERSION

    @property
    def stop(self) -> bool:
        """Stimulation off now (``u`` is ignored)."""
        return bool(self.flags & CommandFlag.STOP)

    @property
    def release(self) -> bool:
        """Stop, and end the session."""
        return bool(self.flags & CommandFlag.RELEASE)


@dataclass(frozen=True)
class Heartbeat:
    """Controller -> rig: keeps the session alive while not stimulating (does not extend a stimulation).

    Parameters
    ----------
    seq : int
        Header sequence number of the datagram [count, uint32; 0: not sent yet].
    stamp_ns : int
        Sender's monotonic clock when it sent the datagram [ns].
    version : int
        Protocol version of the datagram.
    """

    seq: int = 0
    stamp_ns: int = 0
    version: int = VERSION


@dataclass(frozen=True)
class Error:
    """Rig -> controller: something was refused or went wrong.

    Parameters
    ----------
    code : int
        :class:`ErrorCode` value [code].
    message : str
        What happened, for people [text, at most 64 bytes of UTF-8 on the wire].
    seq : int
        Header sequence number of the datagram [count, uint32; 0: not sent yet].
    stamp_ns : int
        Sender's monotonic clock when it sent the datagram [ns].
    version : int
        Protocol version of the datagram.
    """

    code: int
    message: str
    seq: int = 0
    stamp_ns: int = 0
    version: int = VERSION

    @property
    def code_name(self) -> str:
        """Symbolic name of the code (``"E<n>"`` for a code this side does not know)."""
        try:
            return ErrorCode(self.code).name
        except ValueError:
            return f"E{self.code}"


Message = Hello | HelloAck | Sensor | Command | Heartbeat | Error
_TYPE_OF: dict[type, MsgType] = {
    Hello: MsgType.HELLO,
    HelloAck: MsgType.HELLO_ACK,
    Sensor: MsgType.SENSOR,
    Command: MsgType.COMMAND,
    Heartbeat: MsgType.HEARTBEAT,
    Error: MsgType.ERROR,
}
