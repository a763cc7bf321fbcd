"""A quadrature encoder on a microcontroller, streaming one checked ASCII line per sample over (USB) serial.

The line protocol is specified in ``docs/encoder-protocol.md`` (firmware: ``docs/firmware/encoder_stream``)::

    $ENC,<seq>,<t_us>,<count>,<flags>[,<torque_raw>]*<CC>\\r\\n

The protocol itself lives in :mod:`fesmpc.devices.encoder_lines` (import its names from there):
:func:`~fesmpc.devices.encoder_lines.format_line` writes a line, :func:`~fesmpc.devices.encoder_lines.parse_line`
checks and reads one (raising only :class:`~fesmpc.devices.encoder_lines.EncoderProtocolError`), with the flags
and the count-angle conversions. This module is the host side: :class:`SerialEncoder`, a
:class:`~fesmpc.devices.base.Sensor` of the knee angle whose reader thread parses the stream, keeps the newest
sample, and records every sequence gap, garbled line, error flag and device reset as an event. It never
interpolates, smooths or hides anything: a jump in the count is passed through for the supervisor to judge.
:meth:`SerialEncoder.torque` gives the line's optional torque field as a second sensor on the same stream.
"""

from __future__ import annotations

import math
import time
from typing import Any

from ..errors import InputError
from ..extras import require
from ._reader import _ReaderSensor
from .base import DeviceError, SensorBase, SensorSample
from .encoder_lines import (
    _U32,
    BAUD,
    FLAG_TORQUE_ERROR,
    FLAG_TX_DROPPED,
    FLAG_ZERO_ACK,
    FLAG_ZEROED,
    FLAGS_ANGLE_INVALID,
    MAX_LINE_BYTES,
    ZERO_COMMAND,
    EncoderLine,
    EncoderProtocolError,
    count_to_angle_rad,
    parse_line,
)

__all__ = ["SerialEncoder", "EncoderTorque"]


class SerialEncoder(_ReaderSensor):
    """The knee angle from an encoder microcontroller on a serial port (a :class:`~fesmpc.devices.base.Sensor`).

    :meth:`start` opens the port and starts a reader thread; :meth:`read` returns the newest sample at once.
    On start the host sends nothing: the count is what the firmware counted since its power-on (boards that
    reset when the port opens, such as an Arduino Uno, start at 0 there) or since the last :meth:`zero`.

    What the sensor adds to the supervisor's checks:

    * ``fresh`` is False when no new line arrived since the last read, or the newest is older than
      ``stale_after_s`` (so a stopped stream is stale);
    * the angle is NaN while the firmware reports ``FLAGS_ANGLE_INVALID`` (counts lost), and from a device
      reset (the sequence number goes back, or ``FLAG_ZEROED`` drops) until the next successful :meth:`zero`:
      the count's reference is lost then;
    * every sequence gap (lost lines), garbled line, error flag, repeated line, reset and port error is an
      event (see :meth:`drain_events`); nothing is interpolated. The kinds: ``sensor_gap`` (lines lost),
      ``sensor_garbled`` (a line rejected), ``sensor_flag`` (an error flag rose), ``sensor_repeat`` (the same
      sample number again), ``sensor_reset`` (the device restarted: angle NaN until a zero), ``sensor_port``
      (the port failed: the stream stops).

    ``seq`` in a sample is the device's sequence number unwrapped (it keeps counting past 2**32), and
    ``t_device_s`` its unwrapped clock from the first line.

    Parameters
    ----------
    port : str
        Serial port or pyserial URL (``/dev/ttyACM0``, ``loop://``).
    counts_per_rev : int
        Counts per revolution of the knee axis (rig file ``counts_per_rev``) [counts].
    offset_deg : float
        Knee angle at count 0 (rig file ``offset_deg``) [deg].
    invert : bool
        True if the count decreases as the knee flexes (rig file ``invert``).
    torque_Nm_per_count : float or None
        Scale of the line's torque field [N m / ADC count]; None: the firmware sends no torque.
    torque_offset_counts : float
        Torque field at zero torque [ADC counts].
    stale_after_s : float
        A sample older than this is stale [s].
    baud : int
        Baud rate [bit/s] (ignored by native USB boards).
    read_timeout_s : float
        Timeout of each read of the port (and so the longest the reader takes to notice :meth:`close`) [s].
    max_events : int
        Events kept until drained; further ones are counted in ``events_dropped`` [-].
    """

    quantity = "angle"

    def __init__(
        self,
        port: str,
        *,
        counts_per_rev: int,
        offset_deg: float = 0.0,
        invert: bool = False,
        torque_Nm_per_count: float | None = None,
        torque_offset_counts: float = 0.0,
        stale_after_s: float = 0.05,
        baud: int = BAUD,
        read_timeout_s: float = 0.01,
        max_events: int = 1000,
    ) -> None:
        if not (isinstance(counts_per_rev, int) and counts_per_rev > 0):
            raise InputError(f"`counts_per_rev` must be a positive integer, got {counts_per_rev!r}")
        if not math.isfinite(offset_deg):
            raise InputError(f"`offset_deg` must be finite, got {offset_deg!r}")
        if torque_Nm_per_count is not None and not (math.isfinite(torque_Nm_per_count) and torque_Nm_per_count != 0):
            raise InputError(f"`torque_Nm_per_count` must be finite and non-zero, got {torque_Nm_per_count!r}")
        if not math.isfinite(torque_offset_counts):
            raise InputError(f"`torque_offset_counts` must be finite, got {torque_offset_counts!r}")
        if not stale_after_s > 0:
            raise InputError(f"`stale_after_s` must be > 0 s, got {stale_after_s!r}")
        if not 0 < read_timeout_s <= 1.0:
            raise InputError(f"`read_timeout_s` must be in (0, 1] s, got {read_timeout_s!r}")
        self.port = port
        self.counts_per_rev = counts_per_rev
        self.offset_deg = float(offset_deg)
        self.invert = bool(invert)
        self.torque_Nm_per_count = torque_Nm_per_count
        self.torque_offset_counts = float(torque_offset_counts)
        self.stale_after_s = float(stale_after_s)
        self.baud = int(baud)
        self.read_timeout_s = float(read_timeout_s)
        self.max_events = int(max_events)
        super().__init__(self.read_timeout_s + 1.0, f"the encoder reader thread on {port!r} did not stop within 1 s")
        #: Valid lines received [-].
        self.lines = 0
        #: Lines rejected by :func:`~fesmpc.devices.encoder_lines.parse_line`, and stretches of bytes without a
        #: line end [-].
        self.bad_lines = 0
        #: Sequence gaps seen [-].
        self.gaps = 0
        #: Sample numbers missing in those gaps [-].
        self.lost_samples = 0
        #: Events not kept because ``max_events`` were waiting [-].
        self.events_dropped = 0
        self._serial: Any = None
        self._consumed = {"angle": -1, "torque": -1}  # stream position each view last read
        self._reset_state()

    def _reset_state(self) -> None:
        self._n = 0  # valid lines so far: the position in the stream
        self._line: EncoderLine | None = None
        self._seq = -1  # unwrapped
        self._t_dev_s = math.nan  # unwrapped, from the first line
        self._t_host_s = math.nan
        self._invalid_reason: str | None = None  # set at a device reset, cleared by a zero
        self._repeating = False
        self._zero_acked = False

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Open the port and start the reader thread (does nothing if started already).

        Raises
        ------
        DeviceError
            If the port cannot be opened (the message names the port).
        MissingExtraError
            If pyserial is missing (``fesmpc[hardware]``).
        """
        if self._thread is not None:
            return
        serial = require("serial", "hardware", "the serial encoder")
        try:
            port = serial.serial_for_url(
                self.port, baudrate=self.baud, timeout=self.read_timeout_s, write_timeout=0.1, exclusive=True
            )
        except (serial.SerialException, OSError, ValueError) as e:
            raise DeviceError(f"cannot open the encoder port {self.port!r}: {e}") from e
        try:
            port.reset_input_buffer()  # lines buffered before the port was opened are old
        except (serial.SerialException, OSError) as e:
            port.close()
            raise DeviceError(f"cannot flush the encoder port {self.port!r}: {e}") from e
        self._serial = port
        self._reset_state()
        self._start_reader(f"SerialEncoder({self.port})")

    def _release(self) -> None:  # close the port (``close``, inherited, stops the thread first)
        if self._serial is not None:
            try:
                self._serial.close()
            finally:
                self._serial = None

    # ------------------------------------------------------------------ reading
    def read(self) -> SensorSample:
        """The newest knee angle, at once.

        Returns
        -------
        SensorSample
            ``value`` [rad] (NaN before the first line, while an error flag is set, and after a device reset
            until :meth:`zero`); ``fresh`` False if nothing new arrived since the last read or the sample is
            older than ``stale_after_s``.
        """
        with self._lock:
            line, n = self._line, self._n
            seq, t_dev, t_host, invalid = self._seq, self._t_dev_s, self._t_host_s, self._invalid_reason
        if line is None:
            return SensorSample(math.nan, math.nan, math.nan, -1, False, 0)
        value = math.nan
        if invalid is None and not line.flags & FLAGS_ANGLE_INVALID:
            value = count_to_angle_rad(line.count, self.counts_per_rev, self.offset_deg, self.invert)
        return SensorSample(value, t_dev, t_host, seq, self._fresh("angle", n, t_host), line.flags)

    def read_torque(self) -> SensorSample:
        """The newest torque of the line's torque field, at once (what :meth:`torque`'s sensor reads).

        Returns
        -------
        SensorSample
            ``value`` [N m] (NaN if the line has no torque field or ``FLAG_TORQUE_ERROR`` is set); ``fresh`` as
            in :meth:`read`, counted separately.

        Raises
        ------
        DeviceError
            If the encoder was configured without ``torque_Nm_per_count``.
        """
        if self.torque_Nm_per_count is None:
            raise DeviceError(f"the encoder on {self.port!r} has no torque channel (set `torque_Nm_per_count`)")
        with self._lock:
            line, n, seq, t_dev, t_host = self._line, self._n, self._seq, self._t_dev_s, self._t_host_s
        if line is None:
            return SensorSample(math.nan, math.nan, math.nan, -1, False, 0)
        value = math.nan
        if line.torque_raw is not None and not line.flags & FLAG_TORQUE_ERROR:
            value = (line.torque_raw - self.torque_offset_counts) * self.torque_Nm_per_count
        return SensorSample(value, t_dev, t_host, seq, self._fresh("torque", n, t_host), line.flags)

    def _fresh(self, view: str, n: int, t_host: float) -> bool:
        new = n != self._consumed[view]
        self._consumed[view] = n
        return new and time.monotonic() - t_host <= self.stale_after_s

    def torque(self) -> EncoderTorque:
        """The line's torque field as a :class:`~fesmpc.devices.base.Sensor` of quantity "torque".

        Returns
        -------
        EncoderTorque
            A view on this encoder's stream (its ``start``/``close`` start and close this encoder).
        """
        if self.torque_Nm_per_count is None:
            raise DeviceError(f"the encoder on {self.port!r} has no torque channel (set `torque_Nm_per_count`)")
        return EncoderTorque(self)

    def zero(self, timeout_s: float = 0.5) -> None:
        """Zero the count now: send ``Z\\n`` and wait for the firmware's acknowledgement (``FLAG_ZERO_ACK``).

        Call it only with the knee held at ``offset_deg``. It also clears the firmware's latched error flags and
        this sensor's reset state.

        Parameters
        ----------
        timeout_s : float
            How long to wait for the acknowledgement [s].

        Raises
        ------
        DeviceError
            If the sensor is not started, the command cannot be written, or no acknowledgement arrives in time.
        """
        if self._serial is None:
            raise DeviceError("start the encoder before zeroing it")
        with self._lock:
            self._zero_acked = False
        try:
            self._serial.write(ZERO_COMMAND)
            self._serial.flush()
        except Exception as e:  # pyserial raises SerialException, SerialTimeoutException or OSError
            raise DeviceError(f"cannot send the zero command to the encoder on {self.port!r}: {e}") from e
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if self._zero_acked:
                    return
            time.sleep(0.002)
        raise DeviceError(f"the encoder on {self.port!r} did not acknowledge the zero command within {timeout_s} s")

    # ------------------------------------------------------------------ reader thread
    def _event(self, kind: str, detail: str, t_host: float) -> None:
        # called with self._lock held
        if len(self._events) >= self.max_events:
            self.events_dropped += 1
        else:
            self._events.append({"kind": kind, "detail": detail, "t_host_s": t_host})

    def _run(self) -> None:
        ser = self._serial
        buf = bytearray()
        discarding = False  # after a stretch without a line end: drop bytes up to the next one
        while not self._stop.is_set():
            try:
                chunk = ser.read(max(1, ser.in_waiting))
            except Exception as e:  # noqa: BLE001 - safety: any failure of the port (SerialException, OSError, termios.error) ends the samples, an event; the supervisor stops stimulation on the stale angle
                with self._lock:
                    self._event(
                        "sensor_port", f"encoder port {self.port!r} failed: {e}; no more samples", time.monotonic()
                    )
                return
            if not chunk:
                continue
            t_host = time.monotonic()
            buf += chunk
            start = 0
            while True:
                end = buf.find(b"\n", start)
                if end < 0:
                    break
                if discarding:
                    discarding = False
                else:
                    self._handle(bytes(buf[start : end + 1]), t_host)
                start = end + 1
            del buf[:start]
            if len(buf) > MAX_LINE_BYTES:
                if not discarding:
                    with self._lock:
                        self.bad_lines += 1
                        self._event("sensor_garbled", f"{len(buf)} bytes without a line end", t_host)
                    discarding = True
                buf.clear()

    def _handle(self, raw: bytes, t_host: float) -> None:
        try:
            line = parse_line(raw)
        except EncoderProtocolError as e:
            with self._lock:
                self.bad_lines += 1
                self._event("sensor_garbled", f"{e}: {raw[:MAX_LINE_BYTES]!r}", t_host)
            return
        with self._lock:
            prev = self._line
            if prev is None:
                self._seq = line.seq
                self._t_dev_s = 0.0
            else:
                d_seq = (line.seq - prev.seq) % _U32
                reset = d_seq >= _U32 // 2 or (prev.flags & FLAG_ZEROED and not line.flags & FLAG_ZEROED)
                if reset:
                    self._invalid_reason = "device reset"
                    self._event(
                        "sensor_reset",
                        f"encoder restarted (sample {prev.seq} then {line.seq}, flags "
                        f"{prev.flags:#04x} then {line.flags:#04x}): count reference lost, "
                        "angle invalid until zeroed",
                        t_host,
                    )
                    d_seq = 1
                elif d_seq == 0:
                    if not self._repeating:
                        self._event("sensor_repeat", f"sample {line.seq} received again", t_host)
                elif d_seq > 1:
                    self.gaps += 1
                    self.lost_samples += d_seq - 1
                    self._event("sensor_gap", f"sample {prev.seq} then {line.seq}: {d_seq - 1} lost", t_host)
                self._repeating = d_seq == 0
                self._seq += d_seq
                if reset:  # the device clock restarted too: carry on by the host's clock
                    self._t_dev_s += max(0.0, t_host - self._t_host_s)
                else:
                    self._t_dev_s += ((line.t_us - prev.t_us) % _U32) * 1e-6
                rose = line.flags & ~prev.flags & (FLAGS_ANGLE_INVALID | FLAG_TORQUE_ERROR | FLAG_TX_DROPPED)
                if rose:
                    self._event("sensor_flag", f"encoder flags {line.flags:#04x} at sample {line.seq}", t_host)
            if prev is None and line.flags & FLAGS_ANGLE_INVALID:
                self._event("sensor_flag", f"encoder flags {line.flags:#04x} at sample {line.seq}", t_host)
            if line.flags & FLAG_ZERO_ACK:
                self._zero_acked = True
                self._invalid_reason = None
            self._line = line
            self._t_host_s = t_host
            self._n += 1
            self.lines += 1


class EncoderTorque(SensorBase):
    """The torque field of a :class:`SerialEncoder`'s lines, as a :class:`~fesmpc.devices.base.Sensor`.

    Parameters
    ----------
    encoder : SerialEncoder
        The encoder whose stream carries the torque (configured with ``torque_Nm_per_count``).
    """

    quantity = "torque"

    def __init__(self, encoder: SerialEncoder) -> None:
        self.encoder = encoder

    def start(self) -> None:
        """Start the encoder (if not started yet)."""
        self.encoder.start()

    def read(self) -> SensorSample:
        """The newest torque [N m], at once (see :meth:`SerialEncoder.read_torque`)."""
        return self.encoder.read_torque()

    def close(self) -> None:
        """Close the encoder (both views)."""
        self.encoder.close()
