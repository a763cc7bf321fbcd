"""An encoder microcontroller on a pseudo-terminal: streams the lines of ``docs/encoder-protocol.md``.

:class:`EncoderEmulator` opens a pty pair (raw mode; :attr:`EncoderEmulator.port` is the slave path a
:class:`~fesmpc.devices.encoder.SerialEncoder` opens) and, from one thread, sends a line every sample period with
the count of an angle it reads from a callable, quantised as a real encoder does. It answers the host's zero
command as the firmware does and shows the faults of :data:`FAULT_KINDS` on the wire.
"""

from __future__ import annotations

import math
import os
import random
import threading
import time
import tty
from collections.abc import Callable
from types import TracebackType

from ..encoder_lines import (
    FLAG_QUAD_ERROR,
    FLAG_TX_DROPPED,
    FLAG_ZERO_ACK,
    FLAG_ZEROED,
    SAMPLE_RATE_HZ,
    ZERO_COMMAND,
    angle_to_count,
    format_line,
)

__all__ = ["FAULT_KINDS", "EncoderEmulator"]

#: What :meth:`EncoderEmulator.inject` can show, with the meaning of its ``n``:
#:
#: * ``stop``: no more lines until :meth:`EncoderEmulator.resume` (a hung or unplugged board; ``n`` unused);
#: * ``jump``: the count jumps by ``n`` counts from now on (a slipped coupling, lost counts; not flagged);
#: * ``garbled``: the next ``n`` lines are corrupted (their sample numbers are used up, as on a real link):
#:   a wrong checksum, or with ``noise=True`` random bytes instead of the line;
#: * ``gap``: ``n`` sample numbers are skipped (lines lost);
#: * ``freeze``: the last line is sent again, byte for byte, for the next ``n`` periods;
#: * ``quad_error``: the firmware's latched ``FLAG_QUAD_ERROR`` (counts lost) until the host zeroes;
#: * ``reset``: the board restarts: sample number, time and count start again at 0, flags cleared.
FAULT_KINDS: tuple[str, ...] = ("stop", "jump", "garbled", "gap", "freeze", "quad_error", "reset")

_U32 = 1 << 32


class EncoderEmulator:
    """Streams encoder lines on a pty from an angle source.

    Parameters
    ----------
    angle_source : callable
        Called once per sample period from the emulator's thread; returns the knee angle [rad].
    counts_per_rev : int
        Counts per revolution of the emulated encoder [counts].
    offset_deg : float
        Knee angle at count 0 [deg].
    invert : bool
        True if the count decreases as the knee flexes.
    rate_hz : float
        Lines per second [Hz].
    torque_source : callable or None
        Returns the torque [N m] for the line's torque field; None: lines without torque.
    torque_Nm_per_count : float
        Scale of the torque field [N m / ADC count].
    torque_offset_counts : int
        Torque field at zero torque [ADC counts].
    seq0 : int
        First sample number (to test wrapping) [-].
    t0_us : int
        Device time of the first line (to test wrapping) [us].
    seed : int
        Seed of the noise bytes of the ``garbled`` fault.
    """

    def __init__(
        self,
        angle_source: Callable[[], float],
        *,
        counts_per_rev: int = 4000,
        offset_deg: float = 0.0,
        invert: bool = False,
        rate_hz: float = SAMPLE_RATE_HZ,
        torque_source: Callable[[], float] | None = None,
        torque_Nm_per_count: float = 0.01,
        torque_offset_counts: int = 0,
        seq0: int = 0,
        t0_us: int = 0,
        seed: int = 0,
    ) -> None:
        if not rate_hz > 0:
            raise ValueError(f"`rate_hz` must be > 0 Hz, got {rate_hz!r}")
        self.angle_source = angle_source
        self.counts_per_rev = counts_per_rev
        self.offset_deg = offset_deg
        self.invert = invert
        self.period_s = 1.0 / rate_hz
        self.torque_source = torque_source
        self.torque_Nm_per_count = torque_Nm_per_count
        self.torque_offset_counts = torque_offset_counts
        self._seq0, self._t0_us = seq0 % _U32, t0_us % _U32
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._stop_event = threading.Event()
        self._thread: threading.Thread | None = None
        self._master = self._slave = -1
        self._port = ""
        #: Lines written in full [-].
        self.lines_sent = 0
        #: Lines dropped because the pty was full (the host did not read) [-].
        self.lines_dropped = 0
        #: Zero commands received [-].
        self.zero_commands = 0
        self._power_on(time.monotonic())

    def _power_on(self, now: float) -> None:
        self._seq = self._seq0
        self._t_start = now
        self._t_us0 = self._t0_us
        self._count_offset = 0  # added to the ideal count: zero commands and jumps
        self._flags = 0
        self._last_line = b""
        self._stopped = False
        self._garble = 0
        self._garble_noise = False
        self._freeze = 0
        self._dropped_since = False
        self._rx = bytearray()

    # ------------------------------------------------------------------ life cycle
    @property
    def port(self) -> str:
        """Path of the pty's slave side, the serial port the host opens."""
        if not self._port:
            raise RuntimeError("the encoder emulator is not started")
        return self._port

    def start(self) -> EncoderEmulator:
        """Open the pty and start streaming (the board powers on); returns itself."""
        if self._thread is not None:
            raise RuntimeError("the encoder emulator is already started")
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        tty.setraw(self._master)
        os.set_blocking(self._master, False)
        self._port = os.ttyname(self._slave)
        self._stop_event.clear()
        with self._lock:
            self._power_on(time.monotonic())
        self._thread = threading.Thread(target=self._run, name="EncoderEmulator", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread and close the pty (safe to call twice).

        Parameters
        ----------
        timeout_s : float
            Longest wait for the thread to end [s].
        """
        self._stop_event.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout_s)
            if thread.is_alive():
                raise RuntimeError(f"the encoder emulator thread did not stop within {timeout_s} s")
        for attr in ("_master", "_slave"):
            fd = getattr(self, attr)
            if fd >= 0:
                os.close(fd)
                setattr(self, attr, -1)

    def __enter__(self) -> EncoderEmulator:
        return self.start() if self._thread is None else self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    # ------------------------------------------------------------------ faults
    def inject(self, kind: str, n: int = 1, *, noise: bool = False) -> None:
        """Show a fault from the next sample period on (see :data:`FAULT_KINDS`).

        Parameters
        ----------
        kind : str
            One of :data:`FAULT_KINDS`.
        n : int
            Counts to jump by (``jump``, may be negative), lines to corrupt (``garbled``), sample numbers to
            skip (``gap``) or periods to repeat the last line (``freeze``) [-].
        noise : bool
            ``garbled`` only: random bytes instead of a line with a wrong checksum.
        """
        if kind not in FAULT_KINDS:
            raise ValueError(f"unknown encoder fault {kind!r}; one of {', '.join(FAULT_KINDS)}")
        if kind in ("garbled", "gap", "freeze") and n < 1:
            raise ValueError(f"`n` must be >= 1 for {kind!r}, got {n}")
        with self._lock:
            if kind == "stop":
                self._stopped = True
            elif kind == "jump":
                self._count_offset += n
            elif kind == "garbled":
                self._garble, self._garble_noise = n, noise
            elif kind == "gap":
                self._seq = (self._seq + n) % _U32
            elif kind == "freeze":
                self._freeze = n
            elif kind == "quad_error":
                self._flags |= FLAG_QUAD_ERROR
            else:  # reset
                self._seq0, self._t0_us = 0, 0
                self._power_on(time.monotonic())

    def resume(self) -> None:
        """Stream again after a ``stop``."""
        with self._lock:
            self._stopped = False

    # ------------------------------------------------------------------ thread
    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop_event.wait(max(0.0, next_t - time.monotonic())):
            now = time.monotonic()
            self._receive()
            with self._lock:
                data = self._next_line(now)
            if data:
                self._write(data)
            next_t = max(next_t + self.period_s, now)

    def _receive(self) -> None:
        try:
            data = os.read(self._master, 256)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # the pty is closing
            return
        with self._lock:
            self._rx += data
            while (i := self._rx.find(b"\n")) >= 0:
                cmd = bytes(self._rx[: i + 1])
                del self._rx[: i + 1]
                if cmd == ZERO_COMMAND and not self._stopped:
                    self.zero_commands += 1
                    self._count_offset -= self._count(self._angle())
                    self._flags = (self._flags & ~FLAG_QUAD_ERROR) | FLAG_ZEROED | FLAG_ZERO_ACK
            if len(self._rx) > 64:
                self._rx.clear()

    def _angle(self) -> float:
        return float(self.angle_source())

    def _count(self, angle_rad: float) -> int:
        return angle_to_count(angle_rad, self.counts_per_rev, self.offset_deg, self.invert)

    def _next_line(self, now: float) -> bytes:
        # called with the lock held; returns what to write this period
        if self._stopped:
            return b""
        if self._freeze > 0 and self._last_line:
            self._freeze -= 1
            return self._last_line
        angle = self._angle()
        count = self._count(angle) if math.isfinite(angle) else 0
        count = max(-(1 << 31), min((1 << 31) - 1, count + self._count_offset))
        flags = self._flags | (FLAG_TX_DROPPED if self._dropped_since else 0)
        torque = None
        if self.torque_source is not None:
            torque = round(float(self.torque_source()) / self.torque_Nm_per_count) + self.torque_offset_counts
        t_us = (self._t_us0 + round((now - self._t_start) * 1e6)) % _U32
        line = format_line(self._seq, t_us, count, flags, torque)
        self._seq = (self._seq + 1) % _U32
        self._flags &= ~FLAG_ZERO_ACK
        self._dropped_since = False
        self._last_line = line
        if self._garble > 0:
            self._garble -= 1
            if self._garble_noise:
                return bytes(self._rng.randrange(256) for _ in range(len(line)))
            star = line.index(b"*")
            wrong = b"%02X" % (int(line[star + 1 : star + 3], 16) ^ 0x5A)
            return line[: star + 1] + wrong + b"\r\n"
        return line

    def _write(self, data: bytes) -> None:
        try:
            written = os.write(self._master, data)
        except (BlockingIOError, InterruptedError):
            written = 0
        except OSError:
            return
        with self._lock:
            if written == len(data):
                self.lines_sent += 1
            elif written == 0:  # dropped whole, as the firmware does when its buffer is full
                self.lines_dropped += 1
                self._dropped_since = True
            else:  # cannot happen with a line shorter than the pty buffer; count it as dropped
                self.lines_dropped += 1
