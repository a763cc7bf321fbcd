"""The wire format of the UDP rig protocol (``docs/rig-protocol.md``): messages and their encoding.

Every datagram is a fixed-size, little-endian header (magic, version, type, seq, sender's monotonic time
stamp [ns]) followed by the fixed-size payload of its type and version (version 2 adds the knee motor's
torque; a version-1 peer is answered in version 1).

* the messages (:class:`Hello`, :class:`HelloAck`, :class:`Sensor`, :class:`Command`, :class:`Heartbeat`,
  :class:`Error`) and their enums and flags, defined in :mod:`fesmpc.runtime.wire_messages`;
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
    "VERSIONS",
    "HEADER",
    "SIZES",
    "SIZES_BY_VERSION",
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

from .wire_messages import (
    _MESSAGE_BYTES,
    _NAME_BYTES,
    _TYPE_OF,
    _U32,
    HEADER,
    MAGIC,
    VERSION,
    VERSIONS,
    Command,
    CommandFlag,
    Error,
    ErrorCode,
    Heartbeat,
    Hello,
    HelloAck,
    Message,
    MsgType,
    ProtocolError,
    Sensor,
    SensorFlag,
)

_PAYLOAD_V1: dict[MsgType, struct.Struct] = {
    MsgType.HELLO: struct.Struct("<dd"),
    MsgType.HELLO_ACK: struct.Struct(f"<ddd{_NAME_BYTES}s"),
    MsgType.SENSOR: struct.Struct("<IdddII"),
    MsgType.COMMAND: struct.Struct("<IdI"),
    MsgType.HEARTBEAT: struct.Struct("<"),
    MsgType.ERROR: struct.Struct(f"<H{_MESSAGE_BYTES}s"),
}
# version 2: the motor's torque appended to COMMAND (commanded) and SENSOR (measured), its bound to HELLO_ACK
_PAYLOAD: dict[int, dict[MsgType, struct.Struct]] = {
    1: _PAYLOAD_V1,
    2: _PAYLOAD_V1
    | {
        MsgType.HELLO_ACK: struct.Struct(f"<ddd{_NAME_BYTES}sd"),
        MsgType.SENSOR: struct.Struct("<IdddIId"),
        MsgType.COMMAND: struct.Struct("<IdId"),
    },
}
#: Exact size in bytes of each datagram type (header included) per version.
SIZES_BY_VERSION: dict[int, dict[MsgType, int]] = {
    v: {t: HEADER.size + s.size for t, s in table.items()} for v, table in _PAYLOAD.items()
}
#: Exact size in bytes of each datagram type of :data:`VERSION`.
SIZES: dict[MsgType, int] = SIZES_BY_VERSION[VERSION]


def _fixed_text(text: str, n: int) -> bytes:
    """UTF-8, cut to at most ``n`` bytes on a character boundary (struct pads with zeros)."""
    raw = text.encode("utf-8")
    if len(raw) <= n:
        return raw
    return raw[:n].decode("utf-8", "ignore").encode("utf-8")


def _text(raw: bytes) -> str:
    return raw.split(b"\0", 1)[0].decode("utf-8", "replace")


def _no_motor(t: MsgType, name: str, value: float) -> tuple[()]:
    """Version 1 has no motor: its field must be 0 (a torque is never dropped silently)."""
    if value != 0.0:
        raise InputError(f"cannot encode {t.name} in version 1, which carries no motor: `{name}` = {value!r}")
    return ()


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
    v = msg.version
    if v not in VERSIONS:
        raise InputError(f"cannot encode {t.name}: version {v!r} is not one of {VERSIONS}")
    if isinstance(msg, Hello):
        payload: tuple[Any, ...] = (msg.dt_s, msg.watchdog_s)
    elif isinstance(msg, HelloAck):
        payload = (msg.dt_s, msg.u_max, msg.watchdog_s, _fixed_text(msg.participant, _NAME_BYTES))
        payload += (msg.tau_max_Nm,) if v >= 2 else _no_motor(t, "tau_max_Nm", msg.tau_max_Nm)
    elif isinstance(msg, Sensor):
        payload = (msg.sample, msg.t_s, msg.angle_rad, msg.torque_Nm, msg.cmd_seq, int(msg.flags))
        payload += (msg.motor_Nm,) if v >= 2 else _no_motor(t, "motor_Nm", msg.motor_Nm)
    elif isinstance(msg, Command):
        payload = (msg.sample, msg.u, int(msg.flags))
        payload += (msg.motor_Nm,) if v >= 2 else _no_motor(t, "motor_Nm", msg.motor_Nm)
    elif isinstance(msg, Heartbeat):
        payload = ()
    else:
        payload = (msg.code, _fixed_text(msg.message, _MESSAGE_BYTES))
    try:
        return HEADER.pack(MAGIC, v, int(t), 0, msg.seq, msg.stamp_ns) + _PAYLOAD[v][t].pack(*payload)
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
    if version not in VERSIONS:
        raise ProtocolError(
            f"unsupported version {version} (this side speaks {', '.join(map(str, VERSIONS))})",
            reason="version",
            version=version,
            msg_type=t,
        )
    try:
        mt = MsgType(t)
    except ValueError:
        raise ProtocolError(f"unknown message type {t}", reason="type", version=version, msg_type=t) from None
    size = SIZES_BY_VERSION[version][mt]
    if n != size:
        raise ProtocolError(
            f"{mt.name} datagram of version {version} must be {size} bytes, got {n}",
            reason="size",
            version=version,
            msg_type=t,
        )
    f = _PAYLOAD[version][mt].unpack_from(datagram, HEADER.size)
    motor = f[-1] if version >= 2 and mt in (MsgType.HELLO_ACK, MsgType.SENSOR, MsgType.COMMAND) else 0.0
    if mt is MsgType.HELLO:
        return Hello(f[0], f[1], seq, stamp, version)
    if mt is MsgType.HELLO_ACK:
        return HelloAck(f[0], f[1], f[2], _text(f[3]), seq, stamp, motor, version)
    if mt is MsgType.SENSOR:
        return Sensor(f[0], f[1], f[2], f[3], f[4], f[5], seq, stamp, motor, version)
    if mt is MsgType.COMMAND:
        return Command(f[0], f[1], f[2], seq, stamp, motor, version)
    if mt is MsgType.HEARTBEAT:
        return Heartbeat(seq, stamp, version)
    return Error(f[0], _text(f[1]), seq, stamp, version)


def _stamp(stamp_ns: int | None) -> int:
    return time.monotonic_ns() if stamp_ns is None else stamp_ns


def encode_hello(
    seq: int, dt_s: float, watchdog_s: float, *, stamp_ns: int | None = None, version: int = VERSION
) -> bytes:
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
    version : int
        Protocol version to speak (:data:`VERSIONS`).
    """
    return encode(Hello(dt_s, watchdog_s, seq, _stamp(stamp_ns), version))


def encode_hello_ack(
    seq: int,
    dt_s: float,
    u_max: float,
    watchdog_s: float,
    participant: str,
    *,
    stamp_ns: int | None = None,
    tau_max_Nm: float = 0.0,
    version: int = VERSION,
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
    tau_max_Nm : float
        Version 2: the knee motor's torque bound [N m]; 0: no motor.
    version : int
        Protocol version to speak (the session's).
    """
    return encode(HelloAck(dt_s, u_max, watchdog_s, participant, seq, _stamp(stamp_ns), tau_max_Nm, version))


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
    motor_Nm: float = 0.0,
    version: int = VERSION,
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
    motor_Nm : float
        Version 2: the motor's torque applied over the interval [N m].
    version : int
        Protocol version to speak (the session's).
    """
    return encode(
        Sensor(sample, t_s, angle_rad, torque_Nm, cmd_seq, int(flags), seq, _stamp(stamp_ns), motor_Nm, version)
    )


def encode_command(
    seq: int,
    sample: int,
    u: float,
    flags: int = 0,
    *,
    stamp_ns: int | None = None,
    motor_Nm: float = 0.0,
    version: int = VERSION,
) -> bytes:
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
    motor_Nm : float
        Version 2: the knee motor's torque [N m] (must be 0 in version 1).
    version : int
        Protocol version to speak (the session's).
    """
    return encode(Command(sample, u, int(flags), seq, _stamp(stamp_ns), motor_Nm, version))


def encode_heartbeat(seq: int, *, stamp_ns: int | None = None, version: int = VERSION) -> bytes:
    """HEARTBEAT datagram.

    Parameters
    ----------
    seq : int
        Header sequence number [count, uint32].
    stamp_ns : int, optional
        Sender's time stamp [ns on the monotonic clock] (default: now).
    version : int
        Protocol version to speak (the session's).
    """
    return encode(Heartbeat(seq, _stamp(stamp_ns), version))


def encode_error(seq: int, code: int, message: str, *, stamp_ns: int | None = None, version: int = VERSION) -> bytes:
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
    version : int
        Protocol version to speak (the peer's, where known).
    """
    return encode(Error(int(code), message, seq, _stamp(stamp_ns), version))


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
