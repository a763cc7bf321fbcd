"""The wire format of the UDP rig protocol (``docs/rig-protocol.md``): messages and their encoding.

Every datagram is a fixed-size, little-endian header (magic, version, type, seq, sender's monotonic time
stamp [ns]) followed by the fixed-size payload of its type.

* the messages (:class:`Hello`, :class:`HelloAck`, :class:`Sensor`, :class:`Command`, :class:`Heartbeat`,
  :class:`Error`) and their enums and flags;
* :func:`encode` / :func:`decode` (:class:`ProtocolError` for a datagram that is not a message) and the
  ``encode_*`` helpers that stamp a datagram with the current monotonic time;
* the header sequence numbers (wrap-around comparison, one counter per sender);
* :func:`parse_rig_url`, re-exported from :mod:`fesmpc.runtime.addresses` (with the ``HOST:PORT`` helpers).

Both sides of the link use it: the rig simulator (:mod:`fesmpc.runtime.rigsim`) and the controller's
client (:mod:`fesmpc.runtime.udp`). Only the standard library is used; there is no global mutable state.
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Any

from ..errors import InputError

# re-exported: the rig side and the controller-side client import the address helpers from here
from .addresses import (
    _format_addr as _format_addr,
    _rig_address as _rig_address,
    _split_host_port as _split_host_port,
    parse_rig_url,
)

__all__ = [
    "MAGIC",
    "VERSION",
    "HEADER",
    "SIZES",
    "MsgType",
    "ErrorCode",
    "SensorFlag",
    "CommandFlag",
    "Hello",
    "HelloAck",
    "Sensor",
    "Command",
    "Heartbeat",
    "Error",
    "Message",
    "ProtocolError",
    "encode",
    "decode",
    "encode_hello",
    "encode_hello_ack",
    "encode_sensor",
    "encode_command",
    "encode_heartbeat",
    "encode_error",
    "parse_rig_url",
]

# ------------------------------------------------------------------------------------------ wire format
MAGIC = b"FESM"
VERSION = 1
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


_PAYLOAD: dict[MsgType, struct.Struct] = {
    MsgType.HELLO: struct.Struct("<dd"),
    MsgType.HELLO_ACK: struct.Struct(f"<ddd{_NAME_BYTES}s"),
    MsgType.SENSOR: struct.Struct("<IdddII"),
    MsgType.COMMAND: struct.Struct("<IdI"),
    MsgType.HEARTBEAT: struct.Struct("<"),
    MsgType.ERROR: struct.Struct(f"<H{_MESSAGE_BYTES}s"),
}
#: Exact size in bytes of each datagram type (header included).
SIZES: dict[MsgType, int] = {t: HEADER.size + s.size for t, s in _PAYLOAD.items()}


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
    """

    dt_s: float
    watchdog_s: float
    seq: int = 0
    stamp_ns: int = 0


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
    """

    dt_s: float
    u_max: float
    watchdog_s: float
    participant: str
    seq: int = 0
    stamp_ns: int = 0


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
    """

    sample: int
    t_s: float
    angle_rad: float
    torque_Nm: float
    cmd_seq: int
    flags: int
    seq: int = 0
    stamp_ns: int = 0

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
    """

    sample: int
    u: float
    flags: int = 0
    seq: int = 0
    stamp_ns: int = 0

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
    """

    seq: int = 0
    stamp_ns: int = 0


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
    """

    code: int
    message: str
    seq: int = 0
    stamp_ns: int = 0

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


def _fixed_text(text: str, n: int) -> bytes:
    """UTF-8, cut to at most ``n`` bytes on a character boundary (struct pads with zeros)."""
    raw = text.encode("utf-8")
    if len(raw) <= n:
        return raw
    return raw[:n].decode("utf-8", "ignore").encode("utf-8")


def _text(raw: bytes) -> str:
    return raw.split(b"\0", 1)[0].decode("utf-8", "replace")


def encode(msg: Message) -> bytes:
    """The datagram of ``msg`` (its ``seq`` and ``stamp_ns`` as given). Raises ValueError for a field that
    does not fit its wire type (e.g. a negative seq).

    Parameters
    ----------
    msg : Message
        The message to encode [one of the message classes]; TypeError for anything else.
    """
    try:
        t = _TYPE_OF[type(msg)]
    except KeyError:
        raise TypeError(f"not a protocol message: {msg!r}") from None
    if isinstance(msg, Hello):
        payload: tuple[Any, ...] = (msg.dt_s, msg.watchdog_s)
    elif isinstance(msg, HelloAck):
        payload = (msg.dt_s, msg.u_max, msg.watchdog_s, _fixed_text(msg.participant, _NAME_BYTES))
    elif isinstance(msg, Sensor):
        payload = (msg.sample, msg.t_s, msg.angle_rad, msg.torque_Nm, msg.cmd_seq, int(msg.flags))
    elif isinstance(msg, Command):
        payload = (msg.sample, msg.u, int(msg.flags))
    elif isinstance(msg, Heartbeat):
        payload = ()
    else:
        payload = (msg.code, _fixed_text(msg.message, _MESSAGE_BYTES))
    try:
        return HEADER.pack(MAGIC, VERSION, int(t), 0, msg.seq, msg.stamp_ns) + _PAYLOAD[t].pack(*payload)
    except struct.error as err:
        raise InputError(f"cannot encode {t.name}: {err} ({msg!r})") from None


def decode(datagram: bytes) -> Message:
    """The message in ``datagram``; :class:`ProtocolError` naming what is wrong if it is not one.

    Checked in this order: length of the header, magic, version, type, exact size of the type.
    The reserved header field is ignored.

    Parameters
    ----------
    datagram : bytes
        One received datagram [bytes, as read from the socket].
    """
    n = len(datagram)
    if n < HEADER.size:
        raise ProtocolError(f"datagram too short for the header: {n} bytes (need {HEADER.size})", reason="short")
    magic, version, t, _reserved, seq, stamp = HEADER.unpack_from(datagram)
    if magic != MAGIC:
        raise ProtocolError(f"bad magic {magic!r} (expected {MAGIC!r})", reason="magic")
    if version != VERSION:
        raise ProtocolError(
            f"unsupported version {version} (this side speaks {VERSION})", reason="version", version=version, msg_type=t
        )
    try:
        mt = MsgType(t)
    except ValueError:
        raise ProtocolError(f"unknown message type {t}", reason="type", version=version, msg_type=t) from None
    if n != SIZES[mt]:
        raise ProtocolError(
            f"{mt.name} datagram must be {SIZES[mt]} bytes, got {n}", reason="size", version=version, msg_type=t
        )
    f = _PAYLOAD[mt].unpack_from(datagram, HEADER.size)
    if mt is MsgType.HELLO:
        return Hello(f[0], f[1], seq, stamp)
    if mt is MsgType.HELLO_ACK:
        return HelloAck(f[0], f[1], f[2], _text(f[3]), seq, stamp)
    if mt is MsgType.SENSOR:
        return Sensor(f[0], f[1], f[2], f[3], f[4], f[5], seq, stamp)
    if mt is MsgType.COMMAND:
        return Command(f[0], f[1], f[2], seq, stamp)
    if mt is MsgType.HEARTBEAT:
        return Heartbeat(seq, stamp)
    return Error(f[0], _text(f[1]), seq, stamp)


def _stamp(stamp_ns: int | None) -> int:
    return time.monotonic_ns() if stamp_ns is None else stamp_ns


def encode_hello(seq: int, dt_s: float, watchdog_s: float, *, stamp_ns: int | None = None) -> bytes:
    """HELLO datagram (``stamp_ns`` defaults to now on the monotonic clock).

    Parameters
    ----------
    seq : int
        Header sequence number [count, uint32].
    dt_s : float
        Period the controller runs at [s] (0: accept the rig's).
    watchdog_s : float
        Watchdog asked for [s] (0: the rig's).
    stamp_ns : int, optional
        Sender's time stamp [ns on the monotonic clock] (default: now).
    """
    return encode(Hello(dt_s, watchdog_s, seq, _stamp(stamp_ns)))


def encode_hello_ack(
    seq: int, dt_s: float, u_max: float, watchdog_s: float, participant: str, *, stamp_ns: int | None = None
) -> bytes:
    """HELLO_ACK datagram (the name is cut to 32 bytes of UTF-8).

    Parameters
    ----------
    seq : int
        Header sequence number [count, uint32].
    dt_s : float
        The rig's tick period [s].
    u_max : float
        Highest stimulation the rig accepts [normalised].
    watchdog_s : float
        Watchdog granted [s].
    participant : str
        Name of the rig's participant [text].
    stamp_ns : int, optional
        Sender's time stamp [ns on the monotonic clock] (default: now).
    """
    return encode(HelloAck(dt_s, u_max, watchdog_s, participant, seq, _stamp(stamp_ns)))


def encode_sensor(
    seq: int,
    sample: int,
    t_s: float,
    angle_rad: float,
    torque_Nm: float,
    cmd_seq: int,
    flags: int,
    *,
    stamp_ns: int | None = None,
) -> bytes:
    """SENSOR datagram.

    Parameters
    ----------
    seq : int
        Header sequence number [count, uint32].
    sample : int
        Index of the sample [count, uint32].
    t_s : float
        Rig time of the sample [s].
    angle_rad : float
        Knee angle [rad].
    torque_Nm : float
        Measured torque [N m].
    cmd_seq : int
        Seq of the COMMAND applied over the interval ending at the sample [count, uint32; 0: none].
    flags : int
        :class:`SensorFlag` bits [bit set].
    stamp_ns : int, optional
        Sender's time stamp [ns on the monotonic clock] (default: now).
    """
    return encode(Sensor(sample, t_s, angle_rad, torque_Nm, cmd_seq, int(flags), seq, _stamp(stamp_ns)))


def encode_command(seq: int, sample: int, u: float, flags: int = 0, *, stamp_ns: int | None = None) -> bytes:
    """COMMAND datagram.

    Parameters
    ----------
    seq : int
        Header sequence number [count, uint32].
    sample : int
        Index of the sample answered [count, uint32].
    u : float
        Stimulation [normalised].
    flags : int
        :class:`CommandFlag` bits [bit set].
    stamp_ns : int, optional
        Sender's time stamp [ns on the monotonic clock] (default: now).
    """
    return encode(Command(sample, u, int(flags), seq, _stamp(stamp_ns)))


def encode_heartbeat(seq: int, *, stamp_ns: int | None = None) -> bytes:
    """HEARTBEAT datagram.

    Parameters
    ----------
    seq : int
        Header sequence number [count, uint32].
    stamp_ns : int, optional
        Sender's time stamp [ns on the monotonic clock] (default: now).
    """
    return encode(Heartbeat(seq, _stamp(stamp_ns)))


def encode_error(seq: int, code: int, message: str, *, stamp_ns: int | None = None) -> bytes:
    """ERROR datagram (the message is cut to 64 bytes of UTF-8).

    Parameters
    ----------
    seq : int
        Header sequence number [count, uint32].
    code : int
        :class:`ErrorCode` value [code].
    message : str
        What happened [text].
    stamp_ns : int, optional
        Sender's time stamp [ns on the monotonic clock] (default: now).
    """
    return encode(Error(int(code), message, seq, _stamp(stamp_ns)))


# ------------------------------------------------------------------------------------------ sequence numbers
def _newer(a: int, b: int) -> bool:
    """Whether uint32 ``a`` comes after ``b`` (serial-number arithmetic, wrap-around safe)."""
    return 0 < ((a - b) & _U32) < 0x80000000


class _SeqCounter:
    """Header seq of one sender: 1, 2, ..., 2**32 - 1, 1, ... (0 is never sent)."""

    def __init__(self) -> None:
        self.value = 0

    def next(self) -> int:
        """The seq of the next datagram."""
        self.value = self.value % _U32 + 1
        return self.value
