"""The rig side of the UDP rig protocol: a simulated rig (:class:`RigSimServer`) and its command.

The rig is the clock master: every ``dt`` it applies the newest command, advances (or, on hardware, samples)
the leg and sends one SENSOR datagram. The controller answers each sample with a COMMAND. The rig turns the
stimulation off by itself when commands stop (watchdog), when a command is invalid, and when it shuts down.

* :class:`RigSimServer`: a :class:`~fesmpc.plant.SimulatedLeg` behind the protocol, ticking in real time;
  it is the reference implementation of the rig side of ``docs/rig-protocol.md``.
* :func:`rig_sim_main`: ``fesmpc rig-sim`` / ``python -m fesmpc.runtime.rigsim --listen 127.0.0.1:0`` runs
  it as a process (:mod:`fesmpc.runtime.rigsim_cli`, re-exported here).

The wire format is :mod:`fesmpc.runtime.wire`; the controller's client is :class:`~fesmpc.runtime.udp.UdpRig`.
Only the standard library (socket, struct, select, time) and numpy are used; there is no global mutable state.
"""

from __future__ import annotations

import math
import select
import socket
import struct
import sys
import time
from array import array
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from ..defaults import DT_S
from ..errors import InputError
from .clock import sleep_until_ns
from .rigsim_cli import rig_sim_main
from .wire import (
    _U32,
    VERSION,
    VERSIONS,
    Command,
    ErrorCode,
    Heartbeat,
    Hello,
    MsgType,
    ProtocolError,
    SensorFlag,
    _format_addr,
    _newer,
    _SeqCounter,
    decode,
    encode_error,
    encode_hello_ack,
    encode_sensor,
)

if TYPE_CHECKING:
    from ..model import Participant
    from ..plant import Disturbance, SimulatedLeg
    from ..plant.hybrid import HybridLeg

__all__ = ["RigSimServer", "rig_sim_main"]

# kernel receive time stamps (Linux SO_TIMESTAMPNS: a struct timespec of CLOCK_REALTIME per datagram)
_SO_TIMESTAMPNS = 35
_TIMESPEC = struct.Struct("@ll")
_CMSG_STAMP_SPACE = socket.CMSG_SPACE(_TIMESPEC.size) if hasattr(socket, "CMSG_SPACE") else 0


def _enable_rx_timestamps(sock: socket.socket) -> bool:
    """Ask the kernel to stamp received datagrams; whether it will (Linux on the common architectures)."""
    import platform

    if (
        sys.platform != "linux"
        or not _CMSG_STAMP_SPACE
        or platform.machine()
        not in ("x86_64", "aarch64", "i686", "i386", "armv7l", "armv6l", "riscv64", "ppc64le", "s390x")
    ):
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


def _check_timing(dt: float, watchdog_s: float, session_timeout_s: float, spin_s: float) -> None:
    """ValueError for settings of :class:`RigSimServer` (all [s]) outside their ranges."""
    if not (math.isfinite(dt) and 1e-4 <= dt <= 1.0):
        raise InputError(f"`dt` must be in [0.0001, 1] s, got {dt!r}")
    if not (math.isfinite(watchdog_s) and 2 * dt <= watchdog_s <= 10.0):
        raise InputError(f"`watchdog_s` must be in [2 dt, 10] s = [{2 * dt:g}, 10], got {watchdog_s!r}")
    if not (math.isfinite(session_timeout_s) and session_timeout_s >= watchdog_s):
        raise InputError(f"`session_timeout_s` must be >= watchdog_s, got {session_timeout_s!r}")
    if not 0 <= spin_s < dt:
        raise InputError(f"`spin_s` must be in [0, dt), got {spin_s!r}")


def _bind(host: str, port: int) -> socket.socket:
    """A non-blocking UDP socket bound to ``host:port`` (port 0: an ephemeral one)."""
    infos = socket.getaddrinfo(host, port, 0, socket.SOCK_DGRAM, 0, socket.AI_PASSIVE)
    family, _, _, _, sockaddr = infos[0]
    sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        sock.bind(sockaddr)
    except OSError:
        sock.close()
        raise
    sock.setblocking(False)
    return sock


def _percentiles_us(values_ns: array) -> dict[str, float | None]:
    """Count, median, p99 and max [us] of durations [ns]."""
    if len(values_ns) == 0:
        return {"n": 0, "median": None, "p99": None, "max": None}
    v = np.frombuffer(values_ns, dtype=np.int64) / 1e3
    return {"n": int(v.size), "median": float(np.median(v)), "p99": float(np.percentile(v, 99)), "max": float(v.max())}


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
    host : str
        Where to listen [host name or IP address].
    port : int
        UDP port to listen on [port number; 0: an ephemeral port, see :attr:`address`].
    plant_kind : {"exact", "virtual"}
        The simulated leg (:func:`~fesmpc.plant.make_plant`).
    dt : float
        Tick period [s].
    watchdog_s : float
        Longest silence of the controller [s] before the stimulation is forced off (a HELLO may ask for less).
    seed : int
        Seed of the virtual participant and of the measurement noise [RNG seed] (:func:`~fesmpc.plant.make_plant`).
    m_load : float
        Mass added to the arm [kg].
    fatigue : bool
        Fatigue state on at the full rate [flag].
    disturbances : sequence of Disturbance
        Taps on the arm [each with its own times in s and torques in N m].
    locked_angle : float, optional
        Start with the arm locked at this angle [rad] (isometric test).
    session_timeout_s : float
        A session with no valid datagram for this long ends [s] (another controller may then connect).
    spin_s : float
        Last part of each wait spent spinning [s].
    log : callable, optional
        Receives one line per incident (session start/end, watchdog, rejections) [text]; silent if omitted.
    trace : str, optional
        CSV file receiving, at every tick, ``tick,monotonic_s,u_applied,watchdog`` (what the stimulator did;
        with the motor a fifth column, ``motor_Nm_applied``) [file path].
    motor : bool
        The leg has the participant's knee motor (:func:`~fesmpc.plant.hybrid.make_hybrid_plant`): a
        version-2 session may command its torque within ``[-tau_max, tau_max]``; every stop path, the watchdog
        and a rejected command turn it off with the stimulation [flag].
    versions : tuple of int
        Protocol versions this rig speaks (default all, :data:`~fesmpc.runtime.wire.VERSIONS`); ``(1,)``
        behaves as a version-1 rig, which refuses a version-2 HELLO.
    """

    def __init__(
        self,
        participant: Participant | str,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        plant_kind: Literal["exact", "virtual"] = "exact",
        dt: float = DT_S,
        watchdog_s: float = 0.1,
        seed: int = 0,
        m_load: float = 0.0,
        fatigue: bool = False,
        disturbances: Sequence[Disturbance] = (),
        locked_angle: float | None = None,
        session_timeout_s: float = 5.0,
        spin_s: float = 0.0008,
        log: Callable[[str], None] | None = None,
        trace: str | None = None,
        motor: bool = False,
        versions: tuple[int, ...] = VERSIONS,
    ) -> None:
        from ..model import load_participant
        from ..plant import make_plant
        from ..plant.hybrid import make_hybrid_plant

        _check_timing(dt, watchdog_s, session_timeout_s, spin_s)
        if not versions or any(v not in VERSIONS for v in versions) or (motor and 2 not in versions):
            raise InputError(f"`versions` must be some of {VERSIONS} (2 for a motor), got {versions!r}")
        self.versions = tuple(versions)
        self.participant = load_participant(participant) if isinstance(participant, str) else participant
        #: The knee motor's torque bound [N m] (0: no motor).
        self.tau_max = float(self.participant.motor.tau_max_Nm) if motor else 0.0
        self.u_max = float(min(1.0, self.participant.stimulation.u_max))
        self.dt = float(dt)
        self.watchdog_s = float(watchdog_s)
        self.session_timeout_s = float(session_timeout_s)
        self.spin_s = float(spin_s)
        kw: dict[str, Any] = {"dt": self.dt, "seed": seed, "m_load": m_load, "fatigue": fatigue}
        kw |= {"disturbances": disturbances, "locked_angle": locked_angle}
        self._hybrid_leg: HybridLeg | None = make_hybrid_plant(self.participant, plant_kind, **kw) if motor else None
        self.leg: SimulatedLeg = self._hybrid_leg or make_plant(self.participant, plant_kind, **kw)
        self.leg.write(0.0)  # load / compile the kernels now, not at the first tick
        self.leg.reset()
        self._log = log
        # per-tick record of the stimulation actually applied (for tests and audits): a CSV line per tick,
        # "tick,monotonic_s,u_applied,watchdog", flushed at once
        self._trace = open(trace, "w", buffering=1) if trace else None
        self._dt_ns = int(round(self.dt * 1e9))
        self._sock = _bind(host, port)
        self._rx_stamps = _enable_rx_timestamps(self._sock)
        self._last_drain_ns = 0
        self._tx = _SeqCounter()
        self._stopping = False
        self._init_state()

    def _init_state(self) -> None:
        """No session yet, the clock not started, no statistics."""
        # session
        self._peer: Any = None
        self._wd_ns = int(round(self.watchdog_s * 1e9))
        self._last_rx_ns = 0
        self._last_cmd_rx_ns = 0
        self._last_cmd_seq: int | None = None
        self._u = 0.0
        self._tau = 0.0  # the knee motor's torque held [N m]
        self._version = VERSION  # the session's protocol version: its HELLO's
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
            (
                "ticks",
                "skipped",
                "sensors_sent",
                "sessions",
                "commands",
                "commands_late",
                "stops",
                "rejected",
                "reordered",
                "heartbeats",
                "malformed",
                "unexpected",
                "watchdog_trips",
                "errors_sent",
                "busy",
                "version_refused",
                "send_errors",
                "recv_errors",
            ),
            0,
        )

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
        Returns :meth:`stats`.

        Parameters
        ----------
        duration_s : float, optional
            Return after this long [s] (default: only at :meth:`stop`).
        """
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
                # in a session with kernel receive stamps: sleep, and read what arrived at the ticks
                wait = self._sleep if self._rx_stamps and self._peer is not None else self._wait
                if not sleep_until_ns(deadline, spin_ns, wait):
                    break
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
        return {
            **self._c,
            "tick_lateness_us": _percentiles_us(self._lateness),
            "command_latency_us": _percentiles_us(self._latency),
        }

    # -- internals
    def _say(self, text: str) -> None:
        if self._log is not None:
            self._log(text)

    def _wait(self, until_ns: int, *, until_started: bool = False) -> bool:
        """Handle datagrams as they arrive until ``until_ns`` [ns] (or the first session, ``until_started``);
        whether to go on (False once :meth:`stop` was called)."""
        while not self._stopping and not (until_started and self._started):
            remaining = until_ns - time.monotonic_ns()
            if remaining <= 0:
                break
            try:
                ready, _, _ = select.select([self._sock], [], [], remaining / 1e9)
            except (OSError, ValueError):
                break
            if ready:
                self._drain()
        return not self._stopping

    def _sleep(self, until_ns: int) -> bool:
        """Sleep until ``until_ns`` [ns], datagrams waiting in the socket; whether to go on (no :meth:`stop`)."""
        sleep_until_ns(until_ns)
        return not self._stopping

    def _send(self, data: bytes, addr: Any) -> None:
        try:
            self._sock.sendto(data, addr)
        except OSError:
            self._c["send_errors"] += 1

    def _error(self, addr: Any, code: ErrorCode, message: str, version: int | None = None) -> None:
        """ERROR to ``addr`` in ``version`` (default: the session's to the peer, version 1 to anyone else,
        whose version is unknown: every version decodes version 1)."""
        self._c["errors_sent"] += 1
        v = version if version is not None else (self._version if addr == self._peer else 1)
        self._send(encode_error(self._tx.next(), code, message, version=v), addr)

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
                self._error(addr, ErrorCode.UNSUPPORTED_VERSION, str(err), 1)
            else:
                self._c["malformed"] += 1
                if self._c["malformed"] <= 5 or self._c["malformed"] % 1000 == 0:
                    self._say(f"ignored malformed datagram #{self._c['malformed']} from {_format_addr(addr)}: {err}")
            return
        if isinstance(msg, Hello) and msg.version not in self.versions:
            self._c["version_refused"] += 1
            self._say(f"refused HELLO from {_format_addr(addr)}: version {msg.version}")
            text = f"unsupported version {msg.version} (this side speaks {', '.join(map(str, self.versions))})"
            self._error(addr, ErrorCode.UNSUPPORTED_VERSION, text, 1)  # version 1: every version decodes it
            return
        stop = isinstance(msg, Command) and msg.stop  # a STOP is obeyed in any version this side decodes
        if not (isinstance(msg, Hello) or stop) and (
            msg.version not in self.versions or (addr == self._peer and msg.version != self._version)
        ):  # not a version this rig speaks, or not the session's: as malformed as a datagram can be
            self._c["malformed"] += 1
            return
        if isinstance(msg, Hello):
            self._hello(msg, addr, now)
        elif isinstance(msg, Command):
            self._command(msg, addr, now)
        elif isinstance(msg, Heartbeat):
            if addr != self._peer:
                self._error(addr, ErrorCode.NO_SESSION, "no session: send HELLO first", msg.version)
            else:
                self._c["heartbeats"] += 1
                self._last_rx_ns = now
        else:
            self._c["unexpected"] += 1

    def _hello(self, msg: Hello, addr: Any, now: int) -> None:
        if self._peer is not None and addr != self._peer:
            self._c["busy"] += 1
            self._error(addr, ErrorCode.BUSY, f"busy: session with {_format_addr(self._peer)}", msg.version)
            return
        if not (math.isfinite(msg.dt_s) and math.isfinite(msg.watchdog_s)) or msg.dt_s < 0 or msg.watchdog_s < 0:
            self._error(addr, ErrorCode.BAD_HELLO, "dt_s and watchdog_s must be finite and >= 0", msg.version)
            return
        if msg.dt_s != 0 and abs(msg.dt_s - self.dt) > 1e-9 * self.dt:
            self._error(addr, ErrorCode.BAD_HELLO, f"rig runs at dt={self.dt:g} s, not {msg.dt_s:g} s", msg.version)
            return
        wd = self.watchdog_s if msg.watchdog_s == 0 else min(msg.watchdog_s, self.watchdog_s)
        if wd < 2 * self.dt:
            self._error(addr, ErrorCode.BAD_HELLO, f"watchdog_s must be >= 2 dt = {2 * self.dt:g} s", msg.version)
            return
        if addr != self._peer:
            self._c["sessions"] += 1
            self._say(f"session with {_format_addr(addr)} (watchdog {wd:g} s)")
        self._peer = addr
        self._version = msg.version  # answered in its version: a version-1 controller drives no motor
        self._wd_ns = int(round(wd * 1e9))
        self._u, self._tau, self._u_seq, self._last_cmd_seq = 0.0, 0.0, 0, None
        self._wd = self._rejected = False
        self._last_rx_ns = self._last_cmd_rx_ns = now
        tau_max = self.tau_max if msg.version >= 2 else 0.0
        self._send(
            encode_hello_ack(
                self._tx.next(), self.dt, self.u_max, wd, self.participant.name, tau_max_Nm=tau_max, version=msg.version
            ),
            addr,
        )
        if not self._started:  # the clock starts with the first session: tick 0 now
            self._started = True
            self._t0_ns = time.monotonic_ns()
            self._j = 0

    def _command(self, msg: Command, addr: Any, now: int) -> None:
        if addr != self._peer:
            if not msg.stop:  # a stop is always safe: never answered
                self._error(addr, ErrorCode.NO_SESSION, "no session: send HELLO first", msg.version)
            return
        if msg.stop:
            self._c["stops"] += 1
            self._u, self._tau, self._u_seq = 0.0, 0.0, msg.seq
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
        tau_max = self.tau_max if self._version >= 2 else 0.0
        bad = None
        if not (math.isfinite(msg.u) and 0.0 <= msg.u <= self.u_max):
            bad = f"u={msg.u!r} outside [0, u_max={self.u_max:g}]"
        elif not (math.isfinite(msg.motor_Nm) and abs(msg.motor_Nm) <= tau_max):
            bad = f"motor_Nm={msg.motor_Nm!r} outside [-{tau_max:g}, {tau_max:g}]" + ("" if tau_max else " (no motor)")
        if bad is not None:
            self._c["rejected"] += 1
            self._u, self._tau, self._u_seq, self._rejected = 0.0, 0.0, 0, True
            self._say(f"rejected command {bad} (seq {msg.seq}): stimulation and motor off")
            self._error(addr, ErrorCode.BAD_COMMAND, f"{bad}; stimulation off")
            return
        self._c["commands"] += 1
        self._u, self._tau, self._u_seq = float(msg.u), float(msg.motor_Nm), msg.seq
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
            stale = (self._u > 0.0 or self._tau != 0.0) and now - self._last_cmd_rx_ns > self._wd_ns
            if (silent or stale) and not self._wd:
                self._wd = True
                self._c["watchdog_trips"] += 1
                self._say(
                    f"watchdog: no {'datagram' if silent else 'command'} for {self._wd_ns / 1e9:g} s, stimulation off"
                )
            if self._wd:
                self._u, self._tau, self._u_seq = 0.0, 0.0, 0
            if now - self._last_rx_ns > int(self.session_timeout_s * 1e9):
                self._say(f"session with {_format_addr(self._peer)} timed out")
                self._peer = None
        if self._peer is None:
            self._u, self._tau, self._u_seq = 0.0, 0.0, 0
        j = self._j
        u, tau, u_seq = self._u, self._tau, self._u_seq
        if j > 0:
            if self._hybrid_leg is not None:
                self._hybrid_leg.write((u, tau))
            else:
                self.leg.write(u)
        if self._trace is not None:
            extra = f",{tau:.6f}" if self.tau_max else ""
            self._trace.write(f"{j},{now / 1e9:.6f},{u:.6f},{int(self._wd)}{extra}\n")
        self._c["ticks"] += 1
        self._j += 1
        if not send or self._peer is None:
            return
        r = self.leg.read()
        flags = (
            (SensorFlag.STIMULATING if j > 0 and u > 0.0 else 0)
            | (SensorFlag.WATCHDOG if self._wd else 0)
            | (SensorFlag.LOCKED if self.leg.locked_angle is not None else 0)
            | (SensorFlag.REJECTED if self._rejected else 0)
        )
        sample = j & _U32
        applied = tau if j > 0 and self._version >= 2 else 0.0
        data = encode_sensor(
            self._tx.next(), sample, r.t, r.angle_rad, r.torque_Nm, u_seq if j > 0 else 0, int(flags),
            motor_Nm=applied, version=self._version,
        )  # fmt: skip
        self._send(data, self._peer)
        i = sample & 255
        self._ring_j[i] = j
        self._ring_sent[i] = time.monotonic_ns()
        self._c["sensors_sent"] += 1

    def _shutdown(self) -> None:
        self._u, self._tau, self._u_seq = 0.0, 0.0, 0  # stimulation and the motor off first
        if self._peer is not None:
            self._error(self._peer, ErrorCode.SHUTDOWN, "rig shutting down; stimulation off")
            self._peer = None


if __name__ == "__main__":
    sys.exit(rig_sim_main())
