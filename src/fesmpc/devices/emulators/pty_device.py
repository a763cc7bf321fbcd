"""A device on a pseudo-terminal: the base of the stimulator emulators.

:class:`PtyDevice` opens a pty pair, puts the slave side in raw mode (so that every byte passes untouched) and
runs one device thread that reads what the driver writes to :attr:`PtyDevice.port`, cuts it into frames, hands
each to the protocol, sends the protocol's answers at their due times and runs its timers (watchdog, pulses).
Every received frame is recorded with its arrival time (monotonic clock), so a test can check each frame a
driver sent and the longest gap between two valid packets (:attr:`PtyDevice.max_gap_s`).
"""

from __future__ import annotations

import heapq
import itertools
import math
import os
import random
import select
import threading
import time
import tty
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Sequence
from types import TracebackType
from typing import Generic, Self, TypeVar

from ._framing import FrameSplitter
from ._records import RECORD_LIMIT, DeviceRecord, ReceivedFrame, SentFrame
from .faults import FaultBook, FaultSpec

__all__ = ["PtyDevice", "ReceivedFrame", "SentFrame"]

#: Callback called at each stimulation pulse: (pulse time [s], monotonic clock; current per channel [mA]).
PulseCallback = Callable[[float, tuple[float, ...]], None]

#: Longest the device thread waits for bytes before it looks at its timers again [s].
_MAX_WAIT_S = 0.05

#: Line noise for the ``garbled`` fault: any byte but a start or stop byte.
_NOISE = bytes(b for b in range(256) if b not in (0xF0, 0x0F))


#: A device's parsed packet.
PacketT = TypeVar("PacketT")


class PtyDevice(ABC, Generic[PacketT]):
    """Base of a device emulator on a pseudo-terminal.

    Subclasses implement :meth:`_parse` (check one frame), :meth:`_handle_packet` (act on a valid one),
    :meth:`_handle_invalid`, :meth:`_tick` (timers) and :meth:`_next_deadline`. All state is guarded by one
    re-entrant lock; the callbacks (``on_pulse``) are called from the device thread without it.

    Parameters
    ----------
    n_channels : int
        Number of stimulation channels (for :attr:`current_mA`).
    ack_delay_s : float
        Time from a command's arrival to its answer [s].
    on_pulse : callable or None
        Called as ``on_pulse(t_s, currents_mA)`` at each stimulation pulse, from the device thread (``t_s``: the
        pulse time, monotonic clock [s]; ``currents_mA``: the current delivered per channel from then on,
        channel 1 first [mA]). It must return quickly.
    faults : sequence of FaultSpec
        Faults to arm when the device starts (their ``after_s`` counts from :meth:`start`).
    fault_kinds : tuple of str
        The fault kinds this device knows.
    seed : int
        Seed of the random line noise sent by the ``garbled`` fault.
    record_limit : int
        Entries the record of received and sent frames and of current changes keeps, per kind (the newest;
        :attr:`record_dropped` counts the others).
    """

    #: Device name for messages.
    name: str = "pty device"

    def __init__(
        self,
        *,
        n_channels: int,
        ack_delay_s: float,
        on_pulse: PulseCallback | None,
        faults: Sequence[FaultSpec],
        fault_kinds: tuple[str, ...],
        seed: int = 0,
        record_limit: int = RECORD_LIMIT,
    ) -> None:
        if ack_delay_s < 0:
            raise ValueError(f"ack_delay_s must be >= 0, got {ack_delay_s}")
        self.n_channels = n_channels
        self.ack_delay_s = ack_delay_s
        self.on_pulse = on_pulse
        self._lock = threading.RLock()
        self._stop_event = threading.Event()
        self._thread: threading.Thread | None = None
        self._master = -1
        self._slave = -1
        self._wake_r = -1
        self._wake_w = -1
        self._port = ""
        self._t_start = math.nan
        self._splitter = FrameSplitter()
        self._record = DeviceRecord(record_limit)
        self._outbox: list[tuple[float, int, bytes]] = []
        self._seq = itertools.count()
        self._rx_errors: dict[str, int] = {}
        self._tx_dropped = 0
        self._suppressed = 0
        self._rng = random.Random(seed)
        self._faults = FaultBook(fault_kinds)
        self._initial_faults = tuple(faults)
        for spec in self._initial_faults:  # refuse unknown kinds at construction
            if spec.kind not in fault_kinds:
                raise ValueError(f"unknown fault kind {spec.kind!r}; one of {', '.join(fault_kinds)}")
        self._pulse_times: deque[float] = deque(maxlen=100_000)
        self._pulse_count = 0
        self._callbacks: list[tuple[float, tuple[float, ...]]] = []
        self._callback_errors: list[BaseException] = []
        self._thread_error: BaseException | None = None

    # ----------------------------------------------------------------------------------------- life cycle
    @property
    def port(self) -> str:
        """Path of the pty's slave side, the "serial port" a driver opens (e.g. with pyserial)."""
        if not self._port:
            raise RuntimeError(f"{self.name} emulator is not started")
        return self._port

    @property
    def thread_error(self) -> BaseException | None:
        """The exception that ended the device thread (an emulator bug), if any."""
        with self._lock:
            return self._thread_error

    @property
    def running(self) -> bool:
        """Whether the device thread runs."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def t_start_s(self) -> float:
        """When :meth:`start` was called (monotonic clock) [s] (NaN before)."""
        return self._t_start

    def start(self) -> Self:
        """Open the pty and start the device thread (the device "powers on"); returns itself. An emulator
        starts once only."""
        if not math.isnan(self._t_start):
            raise RuntimeError(f"{self.name} emulator already started (once only: make a new one)")
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self._wake_r, self._wake_w = os.pipe()
        self._port = os.ttyname(self._slave)
        self._stop_event.clear()
        now = time.monotonic()
        with self._lock:
            self._t_start = now
            for spec in self._initial_faults:
                self._faults.add(spec, now + spec.after_s)
            self._on_start(now)
        self._thread = threading.Thread(target=self._run, name=f"{self.name} emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the device thread and close the pty (the device is "unplugged"); safe to call twice. Raises
        ``RuntimeError`` if the device thread had failed (an emulator bug), after closing everything.

        Parameters
        ----------
        timeout_s : float
            Longest wait for the thread to end [s].
        """
        self._stop_event.set()
        if self._wake_w >= 0:
            try:
                os.write(self._wake_w, b"x")
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                raise RuntimeError(f"{self.name} emulator thread did not stop within {timeout_s} s")
            self._thread = None
        for attr in ("_master", "_slave", "_wake_r", "_wake_w"):
            fd = getattr(self, attr)
            if fd >= 0:
                os.close(fd)
                setattr(self, attr, -1)
        if self._thread_error is not None:
            error, self._thread_error = self._thread_error, None
            raise RuntimeError(f"{self.name} emulator thread failed: {error!r}") from error

    def __enter__(self) -> Self:
        return self.start() if math.isnan(self._t_start) else self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    # ------------------------------------------------------------------------------------------- faults
    def inject(
        self,
        kind: str,
        *,
        at_s: float | None = None,
        after_s: float | None = None,
        channel: int = 1,
        code: int | None = None,
        delay_s: float = 0.3,
        count: int | None = None,
    ) -> None:
        """Arm a fault (see the emulator's class docstring for what each kind does on the wire).

        Parameters
        ----------
        kind : str
            The fault kind.
        at_s : float or None
            When it becomes effective (monotonic clock) [s]; None: now (plus ``after_s``).
        after_s : float or None
            Delay from now until it becomes effective [s] (used when ``at_s`` is None).
        channel : int
            Channel concerned, counting from 1 (channel faults).
        code : int or None
            Result or error code (``error_ack``), or None for the emulator's default.
        delay_s : float
            How late the answer comes (``late_ack``) [s].
        count : int or None
            How many answers or events it affects (None: the kind's default, see :class:`FaultSpec`).
        """
        if not 1 <= channel <= self.n_channels:
            raise ValueError(f"channel must be in 1..{self.n_channels}, got {channel}")
        when = at_s if at_s is not None else time.monotonic() + (after_s or 0.0)
        self._faults.add(FaultSpec(kind, 0.0, channel, code, delay_s, count), when)
        self._wake()

    def clear_faults(self, kind: str | None = None) -> None:
        """Disarm every injected fault (of ``kind`` only, if given).

        Parameters
        ----------
        kind : str or None
            The kind to disarm, or None for all.
        """
        self._faults.clear(kind)

    @property
    def pending_faults(self) -> list[tuple[str, float]]:
        """The armed faults as (kind, effective-from time [s], monotonic clock)."""
        return self._faults.pending()

    # ----------------------------------------------------------------------------------------- records
    @property
    def frames(self) -> list[ReceivedFrame]:
        """The frames received since :meth:`start` (or :meth:`clear_record`), oldest first: the newest
        ``record_limit`` of them (:attr:`record_dropped` counts the others)."""
        with self._lock:
            return list(self._record.frames)

    @property
    def sent(self) -> list[SentFrame]:
        """What the device sent since :meth:`start` (or :meth:`clear_record`), oldest first (the newest
        ``record_limit``)."""
        with self._lock:
            return list(self._record.sent)

    @property
    def record_dropped(self) -> dict[str, int]:
        """Entries the bounded record forgot, per kind (``frames``, ``sent``, ``current_changes``)."""
        with self._lock:
            return dict(self._record.dropped)

    @property
    def max_gap_s(self) -> float:
        """Longest gap between two consecutive valid packets received [s] (0 with fewer than two), over the
        whole run since :meth:`start` (or :meth:`clear_record`), forgotten frames included."""
        with self._lock:
            return self._record.max_gap_s

    @property
    def last_valid_s(self) -> float:
        """Arrival time of the last valid packet (monotonic clock) [s] (NaN if none)."""
        with self._lock:
            return self._record.last_valid_s

    @property
    def rx_errors(self) -> dict[str, int]:
        """Count of received frames by what was wrong with them ("crc", "length", "escape", "short",
        "header"), plus "broken" (a start byte inside a frame) and "noise" (bytes outside any frame)."""
        with self._lock:
            out = dict(self._rx_errors)
            out["broken"] = self._splitter.broken_frames
            out["noise"] = self._splitter.noise_bytes
            return out

    @property
    def bad_crc(self) -> int:
        """Frames received with a wrong checksum."""
        return self.rx_errors.get("crc", 0)

    @property
    def bad_length(self) -> int:
        """Frames received with a wrong length field (or too short to hold one)."""
        errors = self.rx_errors
        return errors.get("length", 0) + errors.get("short", 0)

    @property
    def bad_escape(self) -> int:
        """Frames received with a wrong escape (dangling, or an escape of a plain byte)."""
        return self.rx_errors.get("escape", 0)

    @property
    def tx_dropped(self) -> int:
        """Bytes the device could not send because the driver did not read them (pty buffer full)."""
        with self._lock:
            return self._tx_dropped

    def clear_record(self) -> None:
        """Forget the received and sent frames (starts a new measurement of :attr:`max_gap_s`)."""
        with self._lock:
            self._record.clear()

    # --------------------------------------------------------------------------------- delivered current
    def delivered_mA(self, t_s: float | None = None) -> tuple[float, ...]:
        """The current delivered on each channel at time ``t_s``: the amplitude of that channel's last pulse
        at or before ``t_s`` (0 when not stimulating).

        Parameters
        ----------
        t_s : float or None
            Time (monotonic clock) [s]; None: now.

        Returns
        -------
        tuple of float
            Current per channel, channel 1 first [mA].
        """
        t = time.monotonic() if t_s is None else t_s
        with self._lock:
            return self._record.delivered(t, self.n_channels)

    @property
    def current_mA(self) -> tuple[float, ...]:
        """The current delivered on each channel now, channel 1 first [mA]."""
        return self.delivered_mA()

    @property
    def current_changes(self) -> list[tuple[float, tuple[float, ...]]]:
        """The changes of the delivered current (the newest ``record_limit``): (time [s], monotonic clock; current
        per channel [mA])."""
        with self._lock:
            return list(zip(self._record.trace_t, self._record.trace_mA))

    @property
    def pulse_times(self) -> list[float]:
        """Times of the last (up to 100 000) stimulation pulses (monotonic clock) [s]."""
        with self._lock:
            return list(self._pulse_times)

    @property
    def pulse_count(self) -> int:
        """Number of stimulation pulses (pulse periods) since :meth:`start`."""
        with self._lock:
            return self._pulse_count

    @property
    def callback_errors(self) -> list[BaseException]:
        """Exceptions raised by ``on_pulse`` (the device goes on)."""
        with self._lock:
            return list(self._callback_errors)

    # ------------------------------------------------------------------------------- for the subclasses
    def _pulse(self, t_s: float, currents_mA: Sequence[float]) -> None:
        """Record a pulse at ``t_s`` delivering ``currents_mA`` (lock held)."""
        cur = tuple(float(c) for c in currents_mA)
        self._pulse_times.append(t_s)
        self._pulse_count += 1
        self._set_delivered(t_s, cur)
        if self.on_pulse is not None:
            self._callbacks.append((t_s, cur))

    def _set_delivered(self, t_s: float, currents_mA: tuple[float, ...]) -> None:
        """Record the delivered current from ``t_s`` on, if it changed (lock held)."""
        self._record.set_delivered(t_s, currents_mA)

    def _send(self, data: bytes, at_s: float) -> None:
        """Queue ``data`` to be written at ``at_s`` (monotonic clock) [s] (lock held)."""
        heapq.heappush(self._outbox, (at_s, next(self._seq), bytes(data)))

    def _reply(self, frame: bytes, now_s: float) -> None:
        """Queue the answer to a command received at ``now_s``, as the answer faults allow (lock held):
        nothing under ``no_ack`` or ``silent``; ``late_ack`` delays it; ``garbled`` puts noise and a frame
        with a bad checksum before it."""
        if self._quiet(now_s):
            return
        t = now_s + self.ack_delay_s
        late = self._faults.take("late_ack", now_s)
        if late is not None:
            t += late.delay_s
        self._garble(t, now_s)
        self._send(frame, t)

    def _emit(self, frame: bytes, now_s: float) -> None:
        """Queue a packet the device sends by itself (Init, StimulationError), as the faults allow (lock
        held)."""
        if self._quiet(now_s):
            return
        self._garble(now_s, now_s)
        self._send(frame, now_s)

    def _quiet(self, now_s: float) -> bool:
        if self._faults.active("silent", now_s) or self._faults.active("no_ack", now_s):
            self._suppressed += 1
            return True
        return False

    def _garble(self, at_s: float, now_s: float) -> None:
        if self._faults.take("garbled", now_s) is not None:
            noise = bytes(self._rng.choice(_NOISE) for _ in range(self._rng.randint(3, 12)))
            self._send(noise + self._bad_frame(), at_s)

    def _error_code(self, now_s: float, default: int) -> int | None:
        """The result code an ``error_ack`` fault imposes on this answer (consuming it), or None (lock held)."""
        spec = self._faults.take("error_ack", now_s)
        if spec is None:
            return None
        return default if spec.code is None else spec.code

    @abstractmethod
    def _bad_frame(self) -> bytes:
        """A well-framed packet with a wrong checksum (for the ``garbled`` fault)."""

    @property
    def suppressed(self) -> int:
        """Answers and packets the device did not send because of a ``no_ack`` or ``silent`` fault."""
        with self._lock:
            return self._suppressed

    def _count_rx_error(self, kind: str) -> None:
        self._rx_errors[kind] = self._rx_errors.get(kind, 0) + 1

    def _on_start(self, now_s: float) -> None:  # noqa: B027 - a hook whose default is to do nothing
        """Called once under the lock when the device powers on."""

    @abstractmethod
    def _parse(self, raw: bytes) -> tuple[PacketT | None, str]:
        """Check one frame: (the protocol's packet, "") if valid, else (None or a partial packet, the error)."""

    @abstractmethod
    def _handle_packet(self, packet: PacketT, t_s: float) -> None:
        """Act on a valid packet received at ``t_s`` (lock held)."""

    def _handle_invalid(self, packet: PacketT | None, error: str, t_s: float) -> None:  # noqa: B027 - a hook whose default is to do nothing
        """Act on an invalid frame (lock held); by default nothing."""

    def _tick(self, now_s: float) -> None:  # noqa: B027 - a hook whose default is to do nothing
        """Run the timers (lock held)."""

    def _next_deadline(self, now_s: float) -> float:
        """When :meth:`_tick` must run next (monotonic clock) [s]."""
        return math.inf

    # ------------------------------------------------------------------------------------ device thread
    def _wake(self) -> None:
        if self._wake_w >= 0:
            try:
                os.write(self._wake_w, b"x")
            except OSError:
                pass

    def _run(self) -> None:
        try:
            self._loop()
        except Exception as exc:  # noqa: BLE001 - not a safety guard (an emulator): a bug in it is kept for the test to see, not passed for a silent device
            with self._lock:
                self._thread_error = exc

    def _loop(self) -> None:
        while not self._stop_event.is_set():
            now = time.monotonic()
            with self._lock:
                self._tick(now)
                self._flush(now)
                nxt = min(
                    self._next_deadline(now),
                    self._faults.next_time(now),
                    self._outbox[0][0] if self._outbox else math.inf,
                )
                callbacks, self._callbacks = self._callbacks, []
            self._call_back(callbacks)
            wait = min(max(nxt - time.monotonic(), 0.0), _MAX_WAIT_S)
            try:
                ready, _, _ = select.select([self._master, self._wake_r], [], [], wait)
            except (OSError, ValueError):
                return
            if self._wake_r in ready:
                try:
                    os.read(self._wake_r, 64)
                except OSError:
                    pass
            if self._master in ready:
                try:
                    data = os.read(self._master, 4096)
                except BlockingIOError:
                    continue
                except OSError:
                    return
                t = time.monotonic()
                with self._lock:
                    for raw in self._splitter.feed(data):
                        self._receive(raw, t)

    def _receive(self, raw: bytes, t_s: float) -> None:
        packet, error = self._parse(raw)
        ignored = self._faults.active("silent", t_s) is not None
        self._record.receive(ReceivedFrame(t_s, raw, not error, error, ignored))
        if error:
            self._count_rx_error(error)
        if ignored:
            return
        if error or packet is None:
            self._handle_invalid(packet, error, t_s)
        else:
            self._handle_packet(packet, t_s)

    def _flush(self, now_s: float) -> None:
        while self._outbox and self._outbox[0][0] <= now_s:
            _, _, data = heapq.heappop(self._outbox)
            written = self._write(data)
            self._record.send(SentFrame(time.monotonic(), data[:written]))
            self._tx_dropped += len(data) - written

    def _write(self, data: bytes) -> int:
        done = 0
        deadline = time.monotonic() + 0.1
        while done < len(data):
            try:
                done += os.write(self._master, data[done:])
            except BlockingIOError:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                select.select([], [self._master], [], left)
            except OSError:
                break
        return done

    def _call_back(self, callbacks: list[tuple[float, tuple[float, ...]]]) -> None:
        cb = self.on_pulse
        if cb is None:
            return
        for t, cur in callbacks:
            try:
                cb(t, cur)
            except Exception as exc:  # noqa: BLE001 - not a safety guard (an emulator): a failing callback is kept for the test to see; the device goes on
                with self._lock:
                    self._callback_errors.append(exc)
