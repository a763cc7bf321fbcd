"""The controller's side of the UDP rig protocol (``docs/rig-protocol.md``): the client :class:`UdpRig`.

:class:`UdpRig` is the :class:`~fesmpc.runtime.rig.Rig` of the session loop for a rig at ``udp://HOST:PORT``:
it opens a session (HELLO / HELLO_ACK), reads the rig's SENSOR samples and answers each with a COMMAND; the
rig is the clock master. :class:`RigConnectionError` says why no session could be had.

The wire format is :mod:`fesmpc.runtime.wire`; the simulated rig, ``fesmpc rig-sim``, is
:class:`~fesmpc.runtime.rigsim.RigSimServer`. Only the standard library and numpy; no global mutable state.
"""

from __future__ import annotations

import math
import select
import socket
import time
from collections import deque

import numpy as np

from ..defaults import DT_S
from ..errors import FesmpcError, InputError
from ..plant import Reading
from .rig import RigBase
from .wire import (
    _U32,
    VERSION,
    CommandFlag,
    Error,
    ErrorCode,
    HelloAck,
    Message,
    ProtocolError,
    Sensor,
    _format_addr,
    _newer,
    _rig_address,
    _SeqCounter,
    decode,
    encode_command,
    encode_heartbeat,
    encode_hello,
)

__all__ = ["RigConnectionError", "UdpRig"]

#: The client's counters (:meth:`UdpRig.stats`).
_COUNTERS = ("received", "sensors", "malformed", "stale_reads", "seq_gaps", "superseded", "reordered", "duplicates",
             "unexpected", "errors_received", "commands_sent", "commands_on_time", "commands_late", "send_errors",
             "recv_errors")  # fmt: skip


class RigConnectionError(FesmpcError, ConnectionError):
    """No session with the rig: it does not answer, refuses the HELLO, or disagrees with the controller."""


_SPIN_LEAD_S = 1e-4  # UdpRig.read starts spinning this long before a sample's earliest expected arrival [s]


class UdpRig(RigBase):
    """The rig at ``udp://HOST:PORT`` as a :class:`~fesmpc.runtime.rig.Rig` of the session loop.

    Parameters
    ----------
    address : str or (str, int)
        The rig [``udp://HOST:PORT``, ``HOST:PORT`` or ``(host, port)``; port in [1, 65535]].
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
        HELLOs sent before :class:`RigConnectionError` [count].
    connect : bool
        Connect in the constructor (else call :meth:`connect`) [flag].
    keep_sensors : int
        Keep the last this many SENSOR messages received in :attr:`sensors` [count; 0: none], for logging.
    max_events : int
        At most this many entries in :attr:`events` [count] (the counters in :meth:`stats` go on).
    motor : bool
        The session drives the rig's knee motor: the rig must speak version 2 and have one (``tau_max_Nm`` > 0),
        else :class:`RigConnectionError` says which; inputs ``("stim", "motor_Nm")``. Without: a version-1 rig is
        spoken to in version 1 [flag].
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
        dt: float = DT_S,
        watchdog_s: float = 0.0,
        attempts: int = 3,
        connect: bool = True,
        keep_sensors: int = 0,
        max_events: int = 1000,
        spin_s: float = 0.0008,
        motor: bool = False,
    ) -> None:
        super().__init__()
        self.motor = bool(motor)
        #: The protocol version of the session (the newest both sides speak).
        self.version = VERSION
        #: The rig's knee-motor torque bound [N m] (0: none, or not driven).
        self.tau_max_Nm = 0.0
        self.host, self.port = _rig_address(address)
        for name, v in (
            ("timeout_s", timeout_s),
            ("read_timeout_s", read_timeout_s),
            ("dt", dt),
            ("watchdog_s", watchdog_s),
            ("spin_s", spin_s),
        ):
            if not (math.isfinite(v) and v >= 0):
                raise InputError(f"`{name}` must be finite and >= 0, got {v!r}")
        if timeout_s <= 0 or attempts < 1:
            raise InputError("`timeout_s` must be > 0 and `attempts` >= 1")
        half = 0.5 * (dt if dt > 0 else DT_S)
        if not spin_s < half:
            raise InputError(f"`spin_s` must be in [0, dt/2) = [0, {half:g}) s, got {spin_s!r}")
        self.timeout_s = float(timeout_s)
        self.read_timeout_s = float(read_timeout_s)
        self.requested_dt = float(dt)
        self.requested_watchdog_s = float(watchdog_s)
        self.attempts = int(attempts)
        self.max_events = int(max_events)
        self.spin_s = float(spin_s)
        # self.events (RigBase): incidents for the controller's log, dicts with ``kind``, ``detail``, ``t``
        # (``time.monotonic()`` [s]) and ``sample`` (the newest sample index, -1 before any)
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
        self._ring_cmd_mA = np.zeros(256)  # seq -> the current the command stands for [mA]
        self._c: dict[str, int] = dict.fromkeys(_COUNTERS, 0)
        if connect:
            self.connect()

    # -- context manager
    def __enter__(self) -> UdpRig:
        """The rig itself (connected by the constructor or :meth:`connect`)."""
        return self

    def __exit__(self, *exc: object) -> None:
        """:meth:`close` (stimulation off, session ended), whatever ``exc`` (the exception, if any) is."""
        self.close()

    # -- session
    def connect(self) -> None:
        """Open a session: HELLO until HELLO_ACK (``attempts`` x ``timeout_s``), then wait for the first
        sample. Raises :class:`RigConnectionError` with the reason."""
        url = f"udp://{_format_addr((self.host, self.port))}"
        self._close_socket()
        self._sock = self._open_socket(url)
        self._newest, self._newest_index, self._returned = None, -1, None
        self._arrival_offset = math.inf
        self._ring_cmd_seq[:], self._ring_cmd_sample[:], self._ring_answered[:] = 0, -1, -1
        ack: HelloAck | None = None
        try:
            ack = self._handshake(url)
            self._accept(ack, url)
            end = time.monotonic() + self.timeout_s * self.attempts
            while self._newest is None and time.monotonic() < end:
                self._wait_readable(end - time.monotonic())
                self._drain()
            if self._newest is None:
                raise RigConnectionError(
                    f"rig at {url} acknowledged the session but sent no sample within "
                    f"{self.timeout_s * self.attempts:g} s"
                )
        except BaseException:
            self.connected = False
            if ack is not None:
                self._send_stop(release=True)
            self._close_socket()
            raise
        self._event(
            "connected",
            f"{url}: participant {self.participant_name!r}, dt {self.dt:g} s, "
            f"u_max {self.u_max:g}, watchdog {self.watchdog_s:g} s",
        )

    def _open_socket(self, url: str) -> socket.socket:
        """A non-blocking UDP socket connected to the rig (at ``url``, for messages)."""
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
        return sock

    def _handshake(self, url: str) -> HelloAck:
        """HELLO until HELLO_ACK, ``attempts`` times ``timeout_s``; :class:`RigConnectionError` if refused or
        unanswered. A rig that refuses version 2 is asked again in version 1 where the session needs no motor."""
        refused = False
        self.version = VERSION
        for _ in range(self.attempts):
            self._send(
                encode_hello(self._tx.next(), self.requested_dt, self.requested_watchdog_s, version=self.version)
            )
            end = time.monotonic() + self.timeout_s
            while True:
                msg, was_refused = self._recv_until(end)
                refused |= was_refused
                if msg is None:
                    break
                if isinstance(msg, HelloAck):
                    return msg
                if isinstance(msg, Error) and msg.code == ErrorCode.UNSUPPORTED_VERSION:
                    if self.version == 1:
                        continue  # the answer to an earlier version-2 HELLO, after the fall-back: not this one's
                    if self.motor:
                        raise RigConnectionError(
                            f"rig at {url} speaks protocol version 1, which has no knee motor ({msg.message}): "
                            "update the rig to version 2, or run a protocol without the motor"
                        )
                    self.version = 1  # a version-1 rig: stimulation only, as before
                    self._event("protocol_version", f"{url} speaks version 1: stimulation only")
                    self._send(encode_hello(self._tx.next(), self.requested_dt, self.requested_watchdog_s, version=1))
                    end = time.monotonic() + self.timeout_s
                    continue
                if isinstance(msg, Error):
                    raise RigConnectionError(f"rig at {url} refused the session: {msg.code_name}: {msg.message}")
        why = (
            "nothing is listening there (connection refused)"
            if refused
            else "is the rig running, reachable, and is the address right?"
        )
        raise RigConnectionError(
            f"no answer from the rig at {url} to {self.attempts} HELLO (waited {self.timeout_s:g} s each): {why}"
        )

    def _accept(self, ack: HelloAck, url: str) -> None:
        """Take the rig's period, limit and watchdog from ``ack``; :class:`RigConnectionError` if they do not
        suit the controller."""
        if self.requested_dt and abs(ack.dt_s - self.requested_dt) > 1e-9 * self.requested_dt:
            raise RigConnectionError(
                f"rig at {url} runs at dt={ack.dt_s:g} s, the controller at {self.requested_dt:g} s"
            )
        if not (math.isfinite(ack.u_max) and 0 < ack.u_max <= 1 and math.isfinite(ack.dt_s) and ack.dt_s > 0):
            raise RigConnectionError(f"rig at {url} sent an invalid HELLO_ACK: {ack}")
        if ack.version != self.version:
            raise RigConnectionError(f"rig at {url} answered a version-{self.version} HELLO in version {ack.version}")
        if self.motor and not (math.isfinite(ack.tau_max_Nm) and ack.tau_max_Nm > 0):
            raise RigConnectionError(
                f"rig at {url} has no knee motor (its HELLO_ACK gives tau_max {ack.tau_max_Nm:g} N m): start it with "
                "one (fesmpc rig-sim --motor), or run a protocol without the motor"
            )
        self.dt, self.u_max, self.watchdog_s = ack.dt_s, ack.u_max, ack.watchdog_s
        self.tau_max_Nm = float(ack.tau_max_Nm) if self.motor else 0.0
        self.inputs = ("stim", "motor_Nm") if self.motor else ("stim",)
        self.participant_name = ack.participant
        self.connected = True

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
            start = (
                self._newest.t_s + self.dt + self._arrival_offset - _SPIN_LEAD_S
                if self._newest is not None and math.isfinite(self.dt)
                else math.inf
            )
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
                self._event(
                    "stale", f"no new sample within {self.read_timeout_s:g} s; using sample {self._newest_index} again"
                )
        return Reading(s.t_s, s.angle_rad, s.torque_Nm, self._newest_index, fresh)

    def write(self, u: float, current_mA: float = math.nan, *, motor_Nm: float = 0.0) -> None:
        """Send stimulation ``u`` (normalised, finite, in [0, min(1, u_max)]) answering the last sample read.
        ValueError for an invalid ``u``; network trouble is counted, not raised (the rig's watchdog acts).

        Parameters
        ----------
        u : float
            Stimulation [normalised, in [0, min(1, u_max)]].
        current_mA : float
            The current ``u`` stands for [mA] (kept to report what the rig applied: :meth:`delivered_mA`; NaN
            where the caller does not say).
        motor_Nm : float
            The knee motor's torque [N m] in ``[-tau_max_Nm, tau_max_Nm]`` where the session drives it (``motor``);
            otherwise only 0 (anything else is refused).
        """
        if self.motor:
            tau = float(motor_Nm)
            if not (math.isfinite(tau) and abs(tau) <= self.tau_max_Nm):
                raise InputError(f"motor torque must be finite and within +-{self.tau_max_Nm:g} N m, got {motor_Nm!r}")
        else:
            self.no_motor(motor_Nm)
            tau = 0.0
        u = float(u)
        if not (math.isfinite(u) and 0.0 <= u <= 1.0):
            raise InputError(f"stimulation must be finite and in [0, 1], got {u!r}")
        if u > self.u_max:
            raise InputError(
                f"stimulation {u!r} above the rig's limit u_max={self.u_max:g} (participant {self.participant_name!r})"
            )
        if self._sock is None:
            raise RigConnectionError("UdpRig is not connected (call connect())")
        sample = self._answer_sample()
        seq = self._tx.next()
        i = seq & 255
        self._ring_cmd_seq[i] = seq
        self._ring_cmd_sample[i] = sample
        self._ring_cmd_mA[i] = current_mA
        self._ring_answered[sample & 255] = sample
        self.last_command_seq = seq
        self._c["commands_sent"] += 1
        self._send(encode_command(seq, sample & _U32, u, motor_Nm=tau, version=self.version))

    def delivered_mA(self) -> float:
        """The current of the command the rig reported applying over the interval that ended at its newest
        sample [mA]: 0 where it applied none (its watchdog, a rejected command, no command yet), NaN where
        that command is too old to be known here."""
        s = self._newest
        if s is None or s.cmd_seq == 0 or s.watchdog_tripped or s.rejected:
            return 0.0
        i = s.cmd_seq & 255
        return float(self._ring_cmd_mA[i]) if self._ring_cmd_seq[i] == s.cmd_seq else math.nan

    def heartbeat(self) -> None:
        """Keep the session alive without commanding (sent by :meth:`read` when nothing else was sent for
        half the watchdog)."""
        if self._sock is not None:
            self._send(encode_heartbeat(self._tx.next(), version=self.version))

    def stop_stimulation(self) -> None:
        """Stimulation off now (a stop COMMAND, sent three times). Never raises."""
        self._send_stop(release=False)

    def close(self) -> None:
        """Stimulation off, end the session, release the socket. Never raises; idempotent."""
        if self._sock is not None:
            self._send_stop(release=True)
        self.connected = False
        self._close_socket()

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
                seq = self._tx.next()
                self._send(encode_command(seq, self._answer_sample() & _U32, 0.0, int(flags), version=self.version))
            except Exception:  # noqa: BLE001 - safety: the stop is sent three times on every way out, whatever one attempt raised (the rig's watchdog is the last resort)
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
            on_time = (
                msg.cmd_seq != 0
                and self._ring_cmd_seq[i] == msg.cmd_seq
                and self._ring_cmd_sample[i] == self._newest_index - 1
            )
            self._c["commands_on_time" if on_time else "commands_late"] += 1
