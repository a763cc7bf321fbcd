"""The networked rig: the UDP protocol of ``docs/rig-protocol.md``, a rig simulator that speaks it, and the
controller's client :class:`UdpRig`.

The rig is the clock master: every ``dt`` it applies the newest command, advances (or, on hardware, samples)
the leg and sends one SENSOR datagram. The controller answers each sample with a COMMAND. The rig turns the
stimulation off by itself when commands stop (watchdog), when a command is invalid, and when it shuts down.

* :func:`encode` / :func:`decode` and the ``encode_*`` helpers: the wire format (little-endian, fixed sizes).
* :class:`RigSimServer`: a :class:`~fesmpc.plant.SimulatedLeg` behind the protocol, ticking in real time;
  ``python -m fesmpc.runtime.udp --listen 127.0.0.1:0`` (:func:`rig_sim_main`) runs it as a process.
* :class:`UdpRig`: the :class:`~fesmpc.runtime.rig.Rig` of the session loop for a rig at ``udp://HOST:PORT``.

Only the standard library (socket, struct, select, time) and numpy are used; there is no global mutable state.
"""

from __future__ import annotations

import argparse
import json
import math
import select
import signal
import socket
import struct
import sys
import time
from array import array
from collections import deque
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import TYPE_CHECKING, Any, Callable, Sequence, Union

import numpy as np

from ..plant import Reading

if TYPE_CHECKING:
    from ..model import Participant
    from ..plant import Disturbance

__all__ = [
    "MAGIC", "VERSION", "HEADER", "SIZES", "MsgType", "ErrorCode", "SensorFlag", "CommandFlag",
    "Hello", "HelloAck", "Sensor", "Command", "Heartbeat", "Error", "Message",
    "ProtocolError", "RigConnectionError",
    "encode", "decode", "encode_hello", "encode_hello_ack", "encode_sensor", "encode_command",
    "encode_heartbeat", "encode_error",
    "parse_rig_url", "RigSimServer", "UdpRig", "rig_sim_main",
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


class ProtocolError(ValueError):
    """A datagram that is not a valid message of this protocol.

    Attributes
    ----------
    reason : str
        ``"short"``, ``"magic"``, ``"version"``, ``"type"`` or ``"size"``.
    version, msg_type : int or None
        The header's version and type bytes, where the datagram had them.
    """

    def __init__(self, message: str, *, reason: str, version: int | None = None,
                 msg_type: int | None = None) -> None:
        super().__init__(message)
        self.reason = reason
        self.version = version
        self.msg_type = msg_type


class RigConnectionError(ConnectionError):
    """No session with the rig: it does not answer, refuses the HELLO, or disagrees with the controller."""


@dataclass(frozen=True)
class Hello:
    """Controller -> rig: open (or restart) a session. ``0`` means "the rig's default" for both fields."""

    dt_s: float
    watchdog_s: float
    seq: int = 0
    stamp_ns: int = 0


@dataclass(frozen=True)
class HelloAck:
    """Rig -> controller: session accepted, with the rig's period, current limit and effective watchdog."""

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
    """Controller -> rig: stimulation ``u`` (normalised) answering sample ``sample``."""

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
    """Controller -> rig: keeps the session alive while not stimulating (does not extend a stimulation)."""

    seq: int = 0
    stamp_ns: int = 0


@dataclass(frozen=True)
class Error:
    """Rig -> controller: something was refused or went wrong."""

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


Message = Union[Hello, HelloAck, Sensor, Command, Heartbeat, Error]
_TYPE_OF: dict[type, MsgType] = {
    Hello: MsgType.HELLO, HelloAck: MsgType.HELLO_ACK, Sensor: MsgType.SENSOR, Command: MsgType.COMMAND,
    Heartbeat: MsgType.HEARTBEAT, Error: MsgType.ERROR,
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
    does not fit its wire type (e.g. a negative seq)."""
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
        raise ValueError(f"cannot encode {t.name}: {err} ({msg!r})") from None


def decode(datagram: bytes) -> Message:
    """The message in ``datagram``; :class:`ProtocolError` naming what is wrong if it is not one.

    Checked in this order: length of the header, magic, version, type, exact size of the type.
    The reserved header field is ignored.
    """
    n = len(datagram)
    if n < HEADER.size:
        raise ProtocolError(f"datagram too short for the header: {n} bytes (need {HEADER.size})", reason="short")
    magic, version, t, _reserved, seq, stamp = HEADER.unpack_from(datagram)
    if magic != MAGIC:
        raise ProtocolError(f"bad magic {magic!r} (expected {MAGIC!r})", reason="magic")
    if version != VERSION:
        raise ProtocolError(f"unsupported version {version} (this side speaks {VERSION})", reason="version",
                            version=version, msg_type=t)
    try:
        mt = MsgType(t)
    except ValueError:
        raise ProtocolError(f"unknown message type {t}", reason="type", version=version, msg_type=t) from None
    if n != SIZES[mt]:
        raise ProtocolError(f"{mt.name} datagram must be {SIZES[mt]} bytes, got {n}", reason="size",
                            version=version, msg_type=t)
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
    """HELLO datagram (``stamp_ns`` defaults to now on the monotonic clock)."""
    return encode(Hello(dt_s, watchdog_s, seq, _stamp(stamp_ns)))


def encode_hello_ack(seq: int, dt_s: float, u_max: float, watchdog_s: float, participant: str, *,
                     stamp_ns: int | None = None) -> bytes:
    """HELLO_ACK datagram (the name is cut to 32 bytes of UTF-8)."""
    return encode(HelloAck(dt_s, u_max, watchdog_s, participant, seq, _stamp(stamp_ns)))


def encode_sensor(seq: int, sample: int, t_s: float, angle_rad: float, torque_Nm: float, cmd_seq: int,
                  flags: int, *, stamp_ns: int | None = None) -> bytes:
    """SENSOR datagram."""
    return encode(Sensor(sample, t_s, angle_rad, torque_Nm, cmd_seq, int(flags), seq, _stamp(stamp_ns)))


def encode_command(seq: int, sample: int, u: float, flags: int = 0, *, stamp_ns: int | None = None) -> bytes:
    """COMMAND datagram."""
    return encode(Command(sample, u, int(flags), seq, _stamp(stamp_ns)))


def encode_heartbeat(seq: int, *, stamp_ns: int | None = None) -> bytes:
    """HEARTBEAT datagram."""
    return encode(Heartbeat(seq, _stamp(stamp_ns)))


def encode_error(seq: int, code: int, message: str, *, stamp_ns: int | None = None) -> bytes:
    """ERROR datagram (the message is cut to 64 bytes of UTF-8)."""
    return encode(Error(int(code), message, seq, _stamp(stamp_ns)))


def _newer(a: int, b: int) -> bool:
    """Whether uint32 ``a`` comes after ``b`` (serial-number arithmetic, wrap-around safe)."""
    return 0 < ((a - b) & _U32) < 0x80000000


class _SeqCounter:
    """Header seq of one sender: 1, 2, ..., 2**32 - 1, 1, ... (0 is never sent)."""

    def __init__(self) -> None:
        self.value = 0

    def next(self) -> int:
        self.value = self.value % _U32 + 1
        return self.value


# ------------------------------------------------------------------------------------------ addresses
_URL_FORM = "udp://HOST:PORT (e.g. udp://192.168.0.20:5005, udp://[::1]:5005)"


def _split_host_port(text: str, *, allow_port_zero: bool, form: str) -> tuple[str, int]:
    def bad() -> ValueError:
        return ValueError(f"expected {form}, got {text!r}")

    if text.startswith("["):
        end = text.find("]")
        if end < 0 or not text[end + 1:].startswith(":"):
            raise bad()
        host, port_s = text[1:end], text[end + 2:]
    else:
        host, sep, port_s = text.rpartition(":")
        if not sep or ":" in host:
            raise bad()
    if not host or not port_s.isdigit() or not port_s.isascii():
        raise bad()
    port = int(port_s)
    if not (0 if allow_port_zero else 1) <= port <= 65535:
        raise ValueError(f"port must be in [{0 if allow_port_zero else 1}, 65535], got {port} in {text!r}")
    return host, port


def parse_rig_url(url: str) -> tuple[str, int]:
    """``(host, port)`` of a rig URL ``udp://HOST:PORT``; ValueError naming the allowed form otherwise."""
    if not isinstance(url, str) or not url.startswith("udp://"):
        raise ValueError(f"rig URL must be {_URL_FORM}, got {url!r}")
    return _split_host_port(url[len("udp://"):], allow_port_zero=False, form=f"rig URL {_URL_FORM}")


def _rig_address(address: str | tuple[str, int]) -> tuple[str, int]:
    if isinstance(address, tuple):
        if len(address) != 2 or not isinstance(address[0], str) or not isinstance(address[1], int):
            raise ValueError(f"rig address must be (host, port), got {address!r}")
        host, port = address
        if not 1 <= port <= 65535:
            raise ValueError(f"port must be in [1, 65535], got {port}")
        return host, port
    if isinstance(address, str) and address.startswith("udp://"):
        return parse_rig_url(address)
    return _split_host_port(str(address), allow_port_zero=False, form=f"HOST:PORT or {_URL_FORM}")


def _format_addr(addr: Sequence[Any]) -> str:
    host, port = addr[0], addr[1]
    return f"[{host}]:{port}" if ":" in str(host) else f"{host}:{port}"


def _percentiles_us(values_ns: array) -> dict[str, float | None]:
    if len(values_ns) == 0:
        return {"n": 0, "median": None, "p99": None, "max": None}
    v = np.frombuffer(values_ns, dtype=np.int64) / 1e3
    return {"n": int(v.size), "median": float(np.median(v)), "p99": float(np.percentile(v, 99)),
            "max": float(v.max())}


# ------------------------------------------------------------------------------------------ rig simulator
# kernel receive time stamps (Linux SO_TIMESTAMPNS: a struct timespec of CLOCK_REALTIME per datagram)
_SO_TIMESTAMPNS = 35
_TIMESPEC = struct.Struct("@ll")
_CMSG_STAMP_SPACE = socket.CMSG_SPACE(_TIMESPEC.size) if hasattr(socket, "CMSG_SPACE") else 0


def _enable_rx_timestamps(sock: socket.socket) -> bool:
    """Ask the kernel to stamp received datagrams; whether it will (Linux on the common architectures)."""
    import platform

    if sys.platform != "linux" or not _CMSG_STAMP_SPACE or platform.machine() not in (
            "x86_64", "aarch64", "i686", "i386", "armv7l", "armv6l", "riscv64", "ppc64le", "s390x"):
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


def _rx_stamp_ns(ancillary: list[tuple[int, int, bytes]]) -> int:
    """The kernel's CLOCK_REALTIME receive time [ns] from ``recvmsg`` ancillary data (0 if absent)."""
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(data)
            return sec * 1_000_000_000 + nsec
    return 0


def _sleep_until_ns(t_ns: int) -> None:
    """Sleep until ``time.monotonic_ns()`` reaches ``t_ns``."""
    remaining = t_ns - time.monotonic_ns()
    if remaining > 0:
        time.sleep(remaining / 1e9)


class RigSimServer:
    """A simulated rig behind the UDP protocol: the clock master, ticking in real time.

    Waits for a HELLO, answers HELLO_ACK, then every ``dt`` (absolute deadlines from the session start;
    sleeps until ``spin_s`` before the deadline, then spins) takes the newest command, advances the leg by one
    period with it and sends SENSOR. Where the kernel time-stamps received datagrams (Linux), the server
    sleeps during a session instead of waiting on its socket and reads what arrived just before each tick,
    with each datagram's arrival time from the kernel: a controller on the same machine then does not pay
    for waking it (tens of microseconds per COMMAND on a virtual machine); without a session it answers at
    once. The leg starts at t = 0 at the first session and keeps running (with stimulation 0) between
    sessions. See ``docs/rig-protocol.md`` for the rules it enforces.

    Parameters
    ----------
    participant : Participant or str
        The leg's participant (a name or a file path for :func:`~fesmpc.model.load_participant`).
    host, port : str, int
        Where to listen (port 0: an ephemeral port, see :attr:`address`).
    plant_kind : {"exact", "virtual"}
        The simulated leg (:func:`~fesmpc.plant.make_plant`).
    dt : float
        Tick period [s].
    watchdog_s : float
        Longest silence of the controller [s] before the stimulation is forced off (a HELLO may ask for less).
    seed, m_load, fatigue, disturbances, locked_angle
        Passed to :func:`~fesmpc.plant.make_plant`.
    session_timeout_s : float
        A session with no valid datagram for this long ends [s] (another controller may then connect).
    spin_s : float
        Last part of each wait spent spinning [s].
    log : callable, optional
        Receives one line per incident (session start/end, watchdog, rejections); silent if omitted.
    trace : str, optional
        CSV file receiving, at every tick, ``tick,monotonic_s,u_applied,watchdog`` (what the stimulator did).
    """

    def __init__(
        self,
        participant: "Participant | str",
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        plant_kind: str = "exact",
        dt: float = 0.01,
        watchdog_s: float = 0.1,
        seed: int = 0,
        m_load: float = 0.0,
        fatigue: bool = False,
        disturbances: "Sequence[Disturbance]" = (),
        locked_angle: float | None = None,
        session_timeout_s: float = 5.0,
        spin_s: float = 0.0008,
        log: Callable[[str], None] | None = None,
        trace: str | None = None,
    ) -> None:
        from ..model import load_participant
        from ..plant import make_plant

        if not (math.isfinite(dt) and 1e-4 <= dt <= 1.0):
            raise ValueError(f"`dt` must be in [0.0001, 1] s, got {dt!r}")
        if not (math.isfinite(watchdog_s) and 2 * dt <= watchdog_s <= 10.0):
            raise ValueError(f"`watchdog_s` must be in [2 dt, 10] s = [{2 * dt:g}, 10], got {watchdog_s!r}")
        if not (math.isfinite(session_timeout_s) and session_timeout_s >= watchdog_s):
            raise ValueError(f"`session_timeout_s` must be >= watchdog_s, got {session_timeout_s!r}")
        if not 0 <= spin_s < dt:
            raise ValueError(f"`spin_s` must be in [0, dt), got {spin_s!r}")
        self.participant = load_participant(participant) if isinstance(participant, str) else participant
        self.u_max = float(min(1.0, self.participant.stimulation.u_max))
        self.dt = float(dt)
        self.watchdog_s = float(watchdog_s)
        self.session_timeout_s = float(session_timeout_s)
        self.spin_s = float(spin_s)
        self.leg = make_plant(
            self.participant, plant_kind, dt=self.dt, seed=seed, m_load=m_load,  # type: ignore[arg-type]
            fatigue=fatigue, disturbances=disturbances, locked_angle=locked_angle,
        )
        self.leg.write(0.0)  # load / compile the kernels now, not at the first tick
        self.leg.reset()
        self._log = log
        # per-tick record of the stimulation actually applied (for tests and audits): a CSV line per tick,
        # "tick,monotonic_s,u_applied,watchdog", flushed at once
        self._trace = open(trace, "w", buffering=1) if trace else None
        self._dt_ns = int(round(self.dt * 1e9))
        infos = socket.getaddrinfo(host, port, 0, socket.SOCK_DGRAM, 0, socket.AI_PASSIVE)
        family, _, _, _, sockaddr = infos[0]
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self._sock.bind(sockaddr)
        except OSError:
            self._sock.close()
            raise
        self._sock.setblocking(False)
        self._rx_stamps = _enable_rx_timestamps(self._sock)
        self._last_drain_ns = 0
        self._tx = _SeqCounter()
        self._stopping = False
        # session
        self._peer: Any = None
        self._wd_ns = int(round(self.watchdog_s * 1e9))
        self._last_rx_ns = 0
        self._last_cmd_rx_ns = 0
        self._last_cmd_seq: int | None = None
        self._u = 0.0
        self._u_seq = 0
        self._wd = False
        self._rejected = False
        # clock
        self._started = False
        self._t0_ns = 0
        self._j = 0
        self._ring_j = np.full(256, -1, dtype=np.int64)  # tick index of the SENSOR sent in each slot
        self._ring_sent = np.zeros(256, dtype=np.int64)  # ... and when [ns]
        # statistics
        self._lateness = array("q")
        self._latency = array("q")
        self._c: dict[str, int] = dict.fromkeys(
            ("ticks", "skipped", "sensors_sent", "sessions", "commands", "commands_late", "stops", "rejected",
             "reordered", "heartbeats", "malformed", "unexpected", "watchdog_trips", "errors_sent", "busy",
             "version_refused", "send_errors", "recv_errors"), 0)

    # -- public
    @property
    def address(self) -> tuple[str, int]:
        """``(host, port)`` actually bound (the real port when ``port=0``)."""
        a = self._sock.getsockname()
        return a[0], a[1]

    def stop(self) -> None:
        """Ask :meth:`serve` to return (stimulation off); safe from a signal handler or another thread."""
        self._stopping = True

    def close(self) -> None:
        """Release the socket (and the trace file)."""
        self._sock.close()
        if self._trace is not None:
            self._trace.close()

    def serve(self, duration_s: float | None = None) -> dict[str, Any]:
        """Run until :meth:`stop` (or for ``duration_s`` seconds); stimulation off on every way out.
        Returns :meth:`stats`."""
        end = None if duration_s is None else time.monotonic_ns() + int(duration_s * 1e9)
        idle_ns = 50_000_000
        spin_ns = int(self.spin_s * 1e9)
        try:
            while not self._stopping:
                now = time.monotonic_ns()
                if end is not None and now >= end:
                    break
                if not self._started:
                    self._wait(now + idle_ns if end is None else min(now + idle_ns, end), until_started=True)
                    continue
                deadline = self._t0_ns + self._j * self._dt_ns
                if self._rx_stamps and self._peer is not None:  # in a session: read at the ticks
                    _sleep_until_ns(deadline - spin_ns)
                else:
                    self._wait(deadline - spin_ns)
                if self._stopping:
                    break
                while time.monotonic_ns() < deadline:
                    pass
                self._drain()
                now = time.monotonic_ns()
                self._lateness.append(now - deadline)
                due = (now - self._t0_ns) // self._dt_ns
                while self._j < due:  # missed deadlines: advance the leg, send nothing (a visible gap)
                    self._tick(send=False)
                    self._c["skipped"] += 1
                self._tick(send=True)
        finally:
            self._shutdown()
        return self.stats()

    def stats(self) -> dict[str, Any]:
        """Counters, tick lateness [us] (actual tick start minus deadline) and command latency [us] (rig
        sends SENSOR j -> receives the COMMAND answering j)."""
        return {**self._c, "tick_lateness_us": _percentiles_us(self._lateness),
                "command_latency_us": _percentiles_us(self._latency)}

    # -- internals
    def _say(self, text: str) -> None:
        if self._log is not None:
            self._log(text)

    def _wait(self, until_ns: int, *, until_started: bool = False) -> None:
        """Handle datagrams as they arrive until ``until_ns`` (or the first session, ``until_started``)."""
        while not self._stopping and not (until_started and self._started):
            remaining = until_ns - time.monotonic_ns()
            if remaining <= 0:
                return
            try:
                ready, _, _ = select.select([self._sock], [], [], remaining / 1e9)
            except (OSError, ValueError):
                return
            if ready:
                self._drain()

    def _send(self, data: bytes, addr: Any) -> None:
        try:
            self._sock.sendto(data, addr)
        except OSError:
            self._c["send_errors"] += 1

    def _error(self, addr: Any, code: ErrorCode, message: str) -> None:
        self._c["errors_sent"] += 1
        self._send(encode_error(self._tx.next(), code, message), addr)

    def _drain(self, limit: int = 256) -> None:
        stamps = self._rx_stamps
        now = time.monotonic_ns()
        to_mono = now - time.time_ns() if stamps else 0  # kernel stamps are wall-clock
        # a stamp converted to before the previous drain or after now means the wall clock stepped (NTP, a
        # resumed VM): the time of this drain is used instead, so the watchdog never sees a future arrival
        earliest = self._last_drain_ns - 1_000_000
        self._last_drain_ns = now
        for _ in range(limit):
            try:
                if stamps:
                    data, anc, _, addr = self._sock.recvmsg(2048, _CMSG_STAMP_SPACE)
                else:
                    data, addr = self._sock.recvfrom(2048)
            except BlockingIOError:
                return
            except OSError:
                self._c["recv_errors"] += 1
                continue
            arrived = _rx_stamp_ns(anc) + to_mono if stamps else 0
            self._handle(data, addr, arrived if earliest <= arrived <= now else time.monotonic_ns())

    def _handle(self, data: bytes, addr: Any, now: int) -> None:
        try:
            msg = decode(data)
        except ProtocolError as err:
            if err.reason == "version" and err.msg_type == MsgType.HELLO:
                self._c["version_refused"] += 1
                self._say(f"refused HELLO from {_format_addr(addr)}: {err}")
                self._error(addr, ErrorCode.UNSUPPORTED_VERSION, str(err))
            else:
                self._c["malformed"] += 1
                if self._c["malformed"] <= 5 or self._c["malformed"] % 1000 == 0:
                    self._say(f"ignored malformed datagram #{self._c['malformed']} from {_format_addr(addr)}: {err}")
            return
        if isinstance(msg, Hello):
            self._hello(msg, addr, now)
        elif isinstance(msg, Command):
            self._command(msg, addr, now)
        elif isinstance(msg, Heartbeat):
            if addr != self._peer:
                self._error(addr, ErrorCode.NO_SESSION, "no session: send HELLO first")
            else:
                self._c["heartbeats"] += 1
                self._last_rx_ns = now
        else:
            self._c["unexpected"] += 1

    def _hello(self, msg: Hello, addr: Any, now: int) -> None:
        if self._peer is not None and addr != self._peer:
            self._c["busy"] += 1
            self._error(addr, ErrorCode.BUSY, f"busy: session with {_format_addr(self._peer)}")
            return
        if not (math.isfinite(msg.dt_s) and math.isfinite(msg.watchdog_s)) or msg.dt_s < 0 or msg.watchdog_s < 0:
            self._error(addr, ErrorCode.BAD_HELLO, "dt_s and watchdog_s must be finite and >= 0")
            return
        if msg.dt_s != 0 and abs(msg.dt_s - self.dt) > 1e-9 * self.dt:
            self._error(addr, ErrorCode.BAD_HELLO, f"rig runs at dt={self.dt:g} s, not {msg.dt_s:g} s")
            return
        wd = self.watchdog_s if msg.watchdog_s == 0 else min(msg.watchdog_s, self.watchdog_s)
        if wd < 2 * self.dt:
            self._error(addr, ErrorCode.BAD_HELLO, f"watchdog_s must be >= 2 dt = {2 * self.dt:g} s")
            return
        if addr != self._peer:
            self._c["sessions"] += 1
            self._say(f"session with {_format_addr(addr)} (watchdog {wd:g} s)")
        self._peer = addr
        self._wd_ns = int(round(wd * 1e9))
        self._u, self._u_seq, self._last_cmd_seq = 0.0, 0, None
        self._wd = self._rejected = False
        self._last_rx_ns = self._last_cmd_rx_ns = now
        self._send(encode_hello_ack(self._tx.next(), self.dt, self.u_max, wd, self.participant.name), addr)
        if not self._started:  # the clock starts with the first session: tick 0 now
            self._started = True
            self._t0_ns = time.monotonic_ns()
            self._j = 0

    def _command(self, msg: Command, addr: Any, now: int) -> None:
        if addr != self._peer:
            if not msg.stop:  # a stop is always safe: never answered
                self._error(addr, ErrorCode.NO_SESSION, "no session: send HELLO first")
            return
        if msg.stop:
            self._c["stops"] += 1
            self._u, self._u_seq = 0.0, msg.seq
            if self._last_cmd_seq is None or _newer(msg.seq, self._last_cmd_seq):
                self._last_cmd_seq = msg.seq
            self._last_rx_ns = self._last_cmd_rx_ns = now
            self._wd = self._rejected = False
            if msg.release:
                self._say(f"session with {_format_addr(addr)} released")
                self._peer = None
            return
        if self._last_cmd_seq is not None and not _newer(msg.seq, self._last_cmd_seq):
            self._c["reordered"] += 1
            return
        self._last_cmd_seq = msg.seq
        if not (math.isfinite(msg.u) and 0.0 <= msg.u <= self.u_max):
            self._c["rejected"] += 1
            self._u, self._u_seq, self._rejected = 0.0, 0, True
            self._say(f"rejected command u={msg.u!r} (seq {msg.seq}): stimulation off")
            self._error(addr, ErrorCode.BAD_COMMAND,
                        f"u={msg.u!r} outside [0, u_max={self.u_max:g}]; stimulation off")
            return
        self._c["commands"] += 1
        self._u, self._u_seq = float(msg.u), msg.seq
        self._last_rx_ns = self._last_cmd_rx_ns = now
        if self._wd:
            self._say("commands resumed: watchdog cleared")
        self._wd = self._rejected = False
        i = msg.sample & 255
        j = int(self._ring_j[i])
        if j >= 0 and (j & _U32) == msg.sample:
            self._latency.append(now - int(self._ring_sent[i]))
            if now > self._t0_ns + (j + 1) * self._dt_ns:  # after the deadline of the tick it was meant for
                self._c["commands_late"] += 1

    def _tick(self, *, send: bool) -> None:
        now = time.monotonic_ns()
        if self._peer is not None:
            silent = now - self._last_rx_ns > self._wd_ns
            stale = self._u > 0.0 and now - self._last_cmd_rx_ns > self._wd_ns
            if (silent or stale) and not self._wd:
                self._wd = True
                self._c["watchdog_trips"] += 1
                self._say(f"watchdog: no {'datagram' if silent else 'command'} for {self._wd_ns / 1e9:g} s, "
                          "stimulation off")
            if self._wd:
                self._u, self._u_seq = 0.0, 0
            if now - self._last_rx_ns > int(self.session_timeout_s * 1e9):
                self._say(f"session with {_format_addr(self._peer)} timed out")
                self._peer = None
        if self._peer is None:
            self._u, self._u_seq = 0.0, 0
        j = self._j
        u, u_seq = self._u, self._u_seq
        if j > 0:
            self.leg.write(u)
        if self._trace is not None:
            self._trace.write(f"{j},{now / 1e9:.6f},{u:.6f},{int(self._wd)}\n")
        self._c["ticks"] += 1
        self._j += 1
        if not send or self._peer is None:
            return
        r = self.leg.read()
        flags = ((SensorFlag.STIMULATING if j > 0 and u > 0.0 else 0)
                 | (SensorFlag.WATCHDOG if self._wd else 0)
                 | (SensorFlag.LOCKED if self.leg.locked_angle is not None else 0)
                 | (SensorFlag.REJECTED if self._rejected else 0))
        sample = j & _U32
        data = encode_sensor(self._tx.next(), sample, r.t, r.angle_rad, r.torque_Nm, u_seq if j > 0 else 0,
                             int(flags))
        self._send(data, self._peer)
        i = sample & 255
        self._ring_j[i] = j
        self._ring_sent[i] = time.monotonic_ns()
        self._c["sensors_sent"] += 1

    def _shutdown(self) -> None:
        self._u, self._u_seq = 0.0, 0  # stimulation off first
        if self._peer is not None:
            self._error(self._peer, ErrorCode.SHUTDOWN, "rig shutting down; stimulation off")
            self._peer = None


# ------------------------------------------------------------------------------------------ client
_SPIN_LEAD_S = 1e-4  # UdpRig.read starts spinning this long before a sample's earliest expected arrival [s]


class UdpRig:
    """The rig at ``udp://HOST:PORT`` as a :class:`~fesmpc.runtime.rig.Rig` of the session loop.

    Parameters
    ----------
    address : str or (str, int)
        ``udp://HOST:PORT``, ``HOST:PORT`` or ``(host, port)``.
    timeout_s : float
        Wait for each answer of the handshake [s]; ``attempts`` HELLOs are sent before giving up.
    read_timeout_s : float
        How long :meth:`read` waits for a new sample when none has arrived since the last read [s]. With the
        rig as the loop's clock (an unpaced loop), use a little more than ``dt`` so that ``read`` returns each
        sample as it arrives; with a loop paced by its own timer, a few ms.
    dt : float
        The controller's period [s]; the rig must run at the same (0 accepts the rig's).
    watchdog_s : float
        Watchdog to ask for [s] (0: the rig's; the rig grants at most its own).
    attempts : int
        HELLOs sent before :class:`RigConnectionError`.
    connect : bool
        Connect in the constructor (else call :meth:`connect`).
    keep_sensors : int
        Keep the last this many SENSOR messages received in :attr:`sensors` (0: none), for logging.
    max_events : int
        At most this many entries in :attr:`events` (the counters in :meth:`stats` go on).
    spin_s : float
        :meth:`read` spins (polls the socket without sleeping) from 0.1 ms before the next sample's earliest
        expected arrival (the rig's time stamp of the newest sample plus ``dt`` plus the quickest transit
        seen) until up to ``spin_s`` after it [s], and sleeps in ``select`` otherwise: a process woken by the
        kernel starts late and on cold caches (a few hundred microseconds). The window opens about when the
        rig sends, so on a machine shared with the rig the two processes spin at the same time for at most
        0.1 ms. In [0, dt/2); 0 never spins.
    """

    def __init__(
        self,
        address: str | tuple[str, int],
        *,
        timeout_s: float = 0.05,
        read_timeout_s: float = 0.005,
        dt: float = 0.01,
        watchdog_s: float = 0.0,
        attempts: int = 3,
        connect: bool = True,
        keep_sensors: int = 0,
        max_events: int = 1000,
        spin_s: float = 0.0008,
    ) -> None:
        self.host, self.port = _rig_address(address)
        for name, v in (("timeout_s", timeout_s), ("read_timeout_s", read_timeout_s), ("dt", dt),
                        ("watchdog_s", watchdog_s), ("spin_s", spin_s)):
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"`{name}` must be finite and >= 0, got {v!r}")
        if timeout_s <= 0 or attempts < 1:
            raise ValueError("`timeout_s` must be > 0 and `attempts` >= 1")
        half = 0.5 * (dt if dt > 0 else 0.01)
        if not spin_s < half:
            raise ValueError(f"`spin_s` must be in [0, dt/2) = [0, {half:g}) s, got {spin_s!r}")
        self.timeout_s = float(timeout_s)
        self.read_timeout_s = float(read_timeout_s)
        self.requested_dt = float(dt)
        self.requested_watchdog_s = float(watchdog_s)
        self.attempts = int(attempts)
        self.max_events = int(max_events)
        self.spin_s = float(spin_s)
        #: Incidents for the controller's log: dicts with ``kind``, ``detail``, ``t`` (``time.monotonic()``
        #: [s]) and ``sample`` (the newest sample index, -1 before any).
        self.events: list[dict[str, Any]] = []
        #: The last SENSOR messages received (when ``keep_sensors`` > 0), oldest first.
        self.sensors: deque[Sensor] = deque(maxlen=max(0, int(keep_sensors)))
        self.dt = math.nan
        self.u_max = math.nan
        self.watchdog_s = math.nan
        self.participant_name = ""
        self.connected = False
        self.last_command_seq = 0
        self._sock: socket.socket | None = None
        self._tx = _SeqCounter()
        self._newest: Sensor | None = None
        self._newest_index = -1  # unwrapped sample index of _newest
        # smallest arrival time (time.monotonic()) minus the rig's stamp t_s seen, creeping up 1 us per sample
        # to follow a drift between the two clocks, restarted on a jump of more than dt [s]
        self._arrival_offset = math.inf
        self._returned: int | None = None  # unwrapped index of the sample last returned by read()
        self._last_send = 0.0
        self._unreachable = False
        self._stale_episode = False
        self._events_dropped = 0
        self._ring_cmd_seq = np.zeros(256, dtype=np.int64)  # seq -> sample it answered
        self._ring_cmd_sample = np.full(256, -1, dtype=np.int64)
        self._ring_answered = np.full(256, -1, dtype=np.int64)  # sample -> answered at all
        self._c: dict[str, int] = dict.fromkeys(
            ("received", "sensors", "malformed", "stale_reads", "seq_gaps", "superseded", "reordered",
             "duplicates", "unexpected", "errors_received", "commands_sent", "commands_on_time",
             "commands_late", "send_errors", "recv_errors"), 0)
        if connect:
            self.connect()

    # -- context manager
    def __enter__(self) -> "UdpRig":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- session
    def connect(self) -> None:
        """Open a session: HELLO until HELLO_ACK (``attempts`` x ``timeout_s``), then wait for the first
        sample. Raises :class:`RigConnectionError` with the reason."""
        url = f"udp://{_format_addr((self.host, self.port))}"
        self._close_socket()
        try:
            infos = socket.getaddrinfo(self.host, self.port, 0, socket.SOCK_DGRAM)
        except socket.gaierror as err:
            raise RigConnectionError(f"cannot resolve the rig host {self.host!r} of {url}: {err}") from None
        family, _, _, _, sockaddr = infos[0]
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.connect(sockaddr)  # the kernel then delivers datagrams from the rig's address only
            sock.setblocking(False)
        except OSError as err:
            sock.close()
            raise RigConnectionError(f"cannot reach {url}: {err}") from None
        self._sock = sock
        self._newest, self._newest_index, self._returned = None, -1, None
        self._arrival_offset = math.inf
        self._ring_cmd_seq[:], self._ring_cmd_sample[:], self._ring_answered[:] = 0, -1, -1
        refused = False
        ack: HelloAck | None = None
        try:
            for _ in range(self.attempts):
                self._send(encode_hello(self._tx.next(), self.requested_dt, self.requested_watchdog_s))
                end = time.monotonic() + self.timeout_s
                while ack is None:
                    msg, was_refused = self._recv_until(end)
                    refused |= was_refused
                    if msg is None:
                        break
                    if isinstance(msg, HelloAck):
                        ack = msg
                    elif isinstance(msg, Error):
                        raise RigConnectionError(f"rig at {url} refused the session: {msg.code_name}: "
                                                 f"{msg.message}")
                if ack is not None:
                    break
            if ack is None:
                why = ("nothing is listening there (connection refused)" if refused else
                       "is the rig running, reachable, and is the address right?")
                raise RigConnectionError(f"no answer from the rig at {url} to {self.attempts} HELLO "
                                         f"(waited {self.timeout_s:g} s each): {why}")
            if self.requested_dt and abs(ack.dt_s - self.requested_dt) > 1e-9 * self.requested_dt:
                raise RigConnectionError(f"rig at {url} runs at dt={ack.dt_s:g} s, the controller at "
                                         f"{self.requested_dt:g} s")
            if not (math.isfinite(ack.u_max) and 0 < ack.u_max <= 1 and math.isfinite(ack.dt_s) and ack.dt_s > 0):
                raise RigConnectionError(f"rig at {url} sent an invalid HELLO_ACK: {ack}")
            self.dt, self.u_max, self.watchdog_s = ack.dt_s, ack.u_max, ack.watchdog_s
            self.participant_name = ack.participant
            self.connected = True
            end = time.monotonic() + self.timeout_s * self.attempts
            while self._newest is None and time.monotonic() < end:
                self._wait_readable(end - time.monotonic())
                self._drain()
            if self._newest is None:
                raise RigConnectionError(f"rig at {url} acknowledged the session but sent no sample within "
                                         f"{self.timeout_s * self.attempts:g} s")
        except BaseException:
            self.connected = False
            if ack is not None:
                self._send_stop(release=True)
            self._close_socket()
            raise
        self._event("connected", f"{url}: participant {self.participant_name!r}, dt {self.dt:g} s, "
                                 f"u_max {self.u_max:g}, watchdog {self.watchdog_s:g} s")

    def _recv_until(self, end: float) -> tuple[Message | None, bool]:
        """Next decodable message before ``end`` (None at the deadline); whether a 'refused' came."""
        refused = False
        while True:
            assert self._sock is not None
            try:
                data = self._sock.recv(2048)
            except BlockingIOError:
                remaining = end - time.monotonic()
                if remaining <= 0:
                    return None, refused
                self._wait_readable(remaining)
                continue
            except ConnectionRefusedError:
                refused = True
                continue
            except OSError:
                self._c["recv_errors"] += 1
                return None, refused
            self._c["received"] += 1
            try:
                msg = decode(data)
            except ProtocolError as err:
                self._c["malformed"] += 1
                self._event("malformed", str(err))
                continue
            if isinstance(msg, Sensor):
                self._sensor(msg)
                continue
            return msg, refused

    # -- Rig protocol
    def read(self) -> Reading:
        """The newest sample: fresh if it is newer than the last one returned (waiting up to
        ``read_timeout_s`` for one), else the last values with ``fresh=False``. Never raises for network
        trouble or bad datagrams (see :attr:`events` and :meth:`stats`)."""
        if self._sock is None:
            raise RigConnectionError("UdpRig is not connected (call connect())")
        now = time.monotonic()
        if now - self._last_send > 0.5 * (self.watchdog_s if math.isfinite(self.watchdog_s) else 0.1):
            self.heartbeat()
        self._drain()
        if not self._has_new():
            end = now + self.read_timeout_s
            spin = self.spin_s
            start = (self._newest.t_s + self.dt + self._arrival_offset - _SPIN_LEAD_S
                     if self._newest is not None and math.isfinite(self.dt) else math.inf)
            while not self._has_new():
                t = time.monotonic()
                remaining = end - t
                if remaining <= 0:
                    break
                if spin > 0.0 and start <= t <= start + _SPIN_LEAD_S + spin:
                    self._drain()  # non-blocking poll: spinning while the sample is due
                    continue
                wait = min(remaining, start - t) if spin > 0.0 and t < start else remaining
                if not self._wait_readable(wait) and wait >= remaining:
                    break
                self._drain()
        s = self._newest
        assert s is not None  # connect() waited for the first sample
        fresh = self._has_new()
        if fresh:
            self._returned = self._newest_index
            self._stale_episode = False
        else:
            self._c["stale_reads"] += 1
            if not self._stale_episode:
                self._stale_episode = True
                self._event("stale", f"no new sample within {self.read_timeout_s:g} s; using sample "
                                     f"{self._newest_index} again")
        return Reading(s.t_s, s.angle_rad, s.torque_Nm, self._newest_index, fresh)

    def write(self, u: float) -> None:
        """Send stimulation ``u`` (normalised, finite, in [0, min(1, u_max)]) answering the last sample read.
        ValueError for an invalid ``u``; network trouble is counted, not raised (the rig's watchdog acts)."""
        u = float(u)
        if not (math.isfinite(u) and 0.0 <= u <= 1.0):
            raise ValueError(f"stimulation must be finite and in [0, 1], got {u!r}")
        if u > self.u_max:
            raise ValueError(f"stimulation {u!r} above the rig's limit u_max={self.u_max:g} "
                             f"(participant {self.participant_name!r})")
        if self._sock is None:
            raise RigConnectionError("UdpRig is not connected (call connect())")
        sample = self._answer_sample()
        seq = self._tx.next()
        i = seq & 255
        self._ring_cmd_seq[i] = seq
        self._ring_cmd_sample[i] = sample
        self._ring_answered[sample & 255] = sample
        self.last_command_seq = seq
        self._c["commands_sent"] += 1
        self._send(encode_command(seq, sample & _U32, u))

    def heartbeat(self) -> None:
        """Keep the session alive without commanding (sent by :meth:`read` when nothing else was sent for
        half the watchdog)."""
        if self._sock is not None:
            self._send(encode_heartbeat(self._tx.next()))

    def stop_stimulation(self) -> None:
        """Stimulation off now (a stop COMMAND, sent three times). Never raises."""
        self._send_stop(release=False)

    def close(self) -> None:
        """Stimulation off, end the session, release the socket. Never raises; idempotent."""
        if self._sock is not None:
            self._send_stop(release=True)
        self.connected = False
        self._close_socket()

    def true_state(self) -> None:
        """None: a rig reports measurements only."""
        return None

    # -- state of the rig
    @property
    def last_sensor(self) -> Sensor | None:
        """The newest SENSOR message received."""
        return self._newest

    @property
    def watchdog_tripped(self) -> bool:
        """The rig's watchdog flag in the newest SENSOR."""
        return self._newest is not None and self._newest.watchdog_tripped

    @property
    def stimulating(self) -> bool:
        """The rig's stimulating flag in the newest SENSOR."""
        return self._newest is not None and self._newest.stimulating

    @property
    def arm_locked(self) -> bool:
        """The rig's arm-locked flag in the newest SENSOR."""
        return self._newest is not None and self._newest.arm_locked

    def stats(self) -> dict[str, int]:
        """Counters: datagrams ``received``, ``malformed``, ``stale_reads``, ``seq_gaps`` (samples never
        received), ``superseded`` (received but newer ones came before the next read), ``commands_on_time`` /
        ``commands_late`` (the interval ending at sample j ran on the command answering j - 1, or on an older
        one although that command was sent), errors and more."""
        return {**self._c, "events_dropped": self._events_dropped}

    # -- internals
    def _answer_sample(self) -> int:
        if self._returned is not None:
            return self._returned
        return self._newest_index if self._newest_index >= 0 else 0

    def _has_new(self) -> bool:
        return self._newest is not None and (self._returned is None or self._newest_index > self._returned)

    def _event(self, kind: str, detail: str) -> None:
        if len(self.events) >= self.max_events:
            self._events_dropped += 1
            return
        self.events.append({"kind": kind, "detail": detail, "t": time.monotonic(), "sample": self._newest_index})

    def _send(self, data: bytes) -> None:
        if self._sock is None:
            return
        try:
            self._sock.send(data)
            self._last_send = time.monotonic()
        except OSError as err:
            self._c["send_errors"] += 1
            self._note_unreachable(err)

    def _send_stop(self, *, release: bool) -> None:
        flags = CommandFlag.STOP | (CommandFlag.RELEASE if release else 0)
        for _ in range(3):
            try:
                self._send(encode_command(self._tx.next(), self._answer_sample() & _U32, 0.0, int(flags)))
            except Exception:  # noqa: BLE001 - stopping must never raise
                pass

    def _close_socket(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            finally:
                self._sock = None

    def _note_unreachable(self, err: OSError) -> None:
        if not self._unreachable:
            self._unreachable = True
            self._event("rig_unreachable", f"{type(err).__name__}: {err}")

    def _wait_readable(self, timeout: float) -> bool:
        if self._sock is None or timeout <= 0:
            return False
        try:
            ready, _, _ = select.select([self._sock], [], [], timeout)
        except (OSError, ValueError):
            return False
        return bool(ready)

    def _drain(self, limit: int = 1000) -> None:
        for _ in range(limit):
            if self._sock is None:
                return
            try:
                data = self._sock.recv(2048)
            except BlockingIOError:
                return
            except ConnectionRefusedError as err:  # ICMP port unreachable: the rig process is gone
                self._c["recv_errors"] += 1
                self._note_unreachable(err)
                continue
            except OSError as err:
                self._c["recv_errors"] += 1
                self._note_unreachable(err)
                return
            self._c["received"] += 1
            try:
                msg = decode(data)
            except ProtocolError as err:
                self._c["malformed"] += 1
                self._event("malformed", str(err))
                continue
            if isinstance(msg, Sensor):
                self._sensor(msg)
            elif isinstance(msg, Error):
                self._c["errors_received"] += 1
                self._event("rig_error", f"{msg.code_name}: {msg.message}")
                if msg.code in (ErrorCode.SHUTDOWN, ErrorCode.NO_SESSION):
                    self.connected = False
            elif isinstance(msg, HelloAck):
                pass  # an answer to a repeated HELLO
            else:
                self._c["unexpected"] += 1
                self._event("unexpected", f"{type(msg).__name__} from the rig")

    def _sensor(self, msg: Sensor) -> None:
        self._unreachable = False
        prev = self._newest
        if prev is not None and not _newer(msg.sample, prev.sample):
            self._c["duplicates" if msg.sample == prev.sample else "reordered"] += 1
            return
        self._c["sensors"] += 1
        if self.sensors.maxlen:
            self.sensors.append(msg)
        if prev is None:
            self._newest_index = msg.sample
        else:
            delta = (msg.sample - prev.sample) & _U32
            if delta > 1:
                self._c["seq_gaps"] += delta - 1
            if self._returned is not None and self._newest_index > self._returned:
                self._c["superseded"] += 1
            self._newest_index += delta
            if msg.watchdog_tripped and not prev.watchdog_tripped:
                self._event("rig_watchdog", "the rig forced the stimulation off: commands stopped")
            elif prev.watchdog_tripped and not msg.watchdog_tripped:
                self._event("rig_watchdog_cleared", "commands resumed")
            if msg.rejected and not prev.rejected:
                self._event("rig_rejected", "the rig rejected a command; stimulation off")
        self._newest = msg
        seen = time.monotonic() - msg.t_s
        if math.isfinite(seen):  # a rig that restarted its clock, or a glitch: start again from this sample
            if not abs(seen - self._arrival_offset) <= self.dt:
                self._arrival_offset = seen
            else:
                self._arrival_offset = min(self._arrival_offset + 1e-6, seen)
        # was the interval ending here driven by the command answering the previous sample?
        prev_index = self._newest_index - 1
        if prev_index >= 0 and self._ring_answered[prev_index & 255] == prev_index:
            i = msg.cmd_seq & 255
            on_time = (msg.cmd_seq != 0 and self._ring_cmd_seq[i] == msg.cmd_seq
                       and self._ring_cmd_sample[i] == self._newest_index - 1)
            self._c["commands_on_time" if on_time else "commands_late"] += 1


# ------------------------------------------------------------------------------------------ process
def _parse_listen(text: str) -> tuple[str, int]:
    return _split_host_port(text, allow_port_zero=True, form="HOST:PORT (e.g. 127.0.0.1:5005, [::1]:0)")


def rig_sim_main(argv: list[str] | None = None) -> int:
    """``fesmpc rig-sim`` / ``python -m fesmpc.runtime.udp``: a simulated rig on UDP.

    Prints ``rig-sim listening on HOST:PORT`` (the real port for port 0) when ready, runs until SIGTERM /
    SIGINT or ``--duration-s``, then prints ``rig-sim stats {json}``; exit status 0 (2 for bad arguments).
    """
    ap = argparse.ArgumentParser(prog="fesmpc rig-sim", description="Simulated leg-extension rig speaking the "
                                 "fesmpc UDP rig protocol (docs/rig-protocol.md).")
    ap.add_argument("--listen", default="127.0.0.1:5005", metavar="HOST:PORT",
                    help="address to listen on (port 0: any free port; default %(default)s)")
    ap.add_argument("--participant", default="P1", help="built-in participant or a participant file")
    ap.add_argument("--plant", choices=("exact", "virtual"), default="exact")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dt", type=float, default=0.01, help="tick period [s] (default %(default)s)")
    ap.add_argument("--watchdog-s", type=float, default=0.1,
                    help="stimulation off after this long without commands [s] (default %(default)s)")
    ap.add_argument("--session-timeout-s", type=float, default=5.0)
    ap.add_argument("--duration-s", type=float, default=None, help="stop after this long [s]")
    ap.add_argument("--load-kg", type=float, default=0.0, help="added load on the arm [kg]")
    ap.add_argument("--fatigue", action="store_true", help="fatigue at the full rate")
    ap.add_argument("--lock-deg", type=float, default=None, help="lock the arm at this flexion [deg]")
    ap.add_argument("--quiet", action="store_true", help="no incident lines on stderr")
    ap.add_argument("--trace", default=None, help="write the stimulation applied at every tick to this CSV file")
    args = ap.parse_args(argv)
    try:
        host, port = _parse_listen(args.listen)
    except ValueError as err:
        ap.error(f"--listen: {err}")

    def log(text: str) -> None:
        print(f"rig-sim: {text}", file=sys.stderr, flush=True)

    try:
        server = RigSimServer(
            args.participant, host=host, port=port, plant_kind=args.plant, dt=args.dt,
            watchdog_s=args.watchdog_s, seed=args.seed, m_load=args.load_kg, fatigue=args.fatigue,
            locked_angle=None if args.lock_deg is None else math.radians(args.lock_deg),
            session_timeout_s=args.session_timeout_s, log=None if args.quiet else log, trace=args.trace,
        )
    except (ValueError, OSError) as err:
        print(f"rig-sim: error: {err}", file=sys.stderr)
        return 2 if isinstance(err, ValueError) else 1
    previous = {s: signal.signal(s, lambda *_: server.stop()) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        print(f"rig-sim listening on {_format_addr(server.address)}", flush=True)
        server._say(f"participant {server.participant.name}, plant {args.plant}, dt {server.dt:g} s, "
            f"watchdog {server.watchdog_s:g} s, u_max {server.u_max:g}")
        stats = server.serve(args.duration_s)
    finally:
        server.close()
        for s, h in previous.items():
            signal.signal(s, h)
    print(f"rig-sim stats {json.dumps(stats)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(rig_sim_main())
