"""A quadrature encoder on a microcontroller, streaming one checked ASCII line per sample over (USB) serial.

The line protocol is specified in ``docs/encoder-protocol.md`` (firmware: ``docs/firmware/encoder_stream``)::

    $ENC,<seq>,<t_us>,<count>,<flags>[,<torque_raw>]*<CC>\\r\\n

:func:`format_line` writes a line, :func:`parse_line` checks and reads one (raising only
:class:`EncoderProtocolError`), and :class:`SerialEncoder` is the host side: a :class:`~fesmpc.devices.base.Sensor`
of the knee angle whose reader thread parses the stream, keeps the newest sample, and records every sequence
gap, garbled line, error flag and device reset as an event. It never interpolates, smooths or hides anything:
a jump in the count is passed through for the supervisor to judge. :meth:`SerialEncoder.torque` gives the
line's optional torque field as a second sensor on the same stream.
"""

from __future__ import annotations

import math
import re
import threading
import time
from dataclasses import dataclass
from typing import Any

from ..errors import InputError
from .base import DeviceError, SensorSample

__all__ = [
    "BAUD",
    "SAMPLE_RATE_HZ",
    "MAX_LINE_BYTES",
    "FLAG_INDEX",
    "FLAG_OVERFLOW",
    "FLAG_QUAD_ERROR",
    "FLAG_TX_DROPPED",
    "FLAG_TORQUE_ERROR",
    "FLAG_ZERO_ACK",
    "FLAG_ZEROED",
    "FLAGS_KNOWN",
    "FLAGS_ANGLE_INVALID",
    "ZERO_COMMAND",
    "EncoderProtocolError",
    "EncoderLine",
    "crc8",
    "format_line",
    "parse_line",
    "count_to_angle_rad",
    "angle_to_count",
    "SerialEncoder",
    "EncoderTorque",
]

#: Lines per second the firmware sends (one per sample period of 2 ms).
SAMPLE_RATE_HZ = 500
#: Baud rate for boards behind a USB-UART bridge (exact on a 16 MHz AVR); native USB (Teensy) ignores it.
BAUD = 500_000
#: Longest valid line, terminator included [bytes] (the longest possible is 59).
MAX_LINE_BYTES = 64
#: The only command the host sends: zero the count (see :meth:`SerialEncoder.zero`).
ZERO_COMMAND = b"Z\n"

FLAG_INDEX = 0x01  #: the index pulse was seen since power-on or the last zero (information)
FLAG_OVERFLOW = 0x02  #: the count left the int32 range (latched until a zero): angle invalid
FLAG_QUAD_ERROR = 0x04  #: an impossible quadrature transition, counts lost (latched until a zero): angle invalid
FLAG_TX_DROPPED = 0x08  #: the firmware dropped lines before this one (its serial buffer was full)
FLAG_TORQUE_ERROR = 0x10  #: this line's torque ADC sample is invalid (not ready, saturated)
FLAG_ZERO_ACK = 0x20  #: the first line after the firmware executed a ``Z`` command
FLAG_ZEROED = 0x40  #: the count was zeroed by ``Z`` since power-on (sticky; a reset clears it)
#: Every defined flag bit; a line with any other bit set is rejected (another protocol version).
FLAGS_KNOWN = 0x7F
#: Flags that make the angle of a line invalid (it is reported as NaN).
FLAGS_ANGLE_INVALID = FLAG_OVERFLOW | FLAG_QUAD_ERROR

_U32 = 1 << 32
_I32_MIN, _I32_MAX = -(1 << 31), (1 << 31) - 1
_PREFIX = b"$ENC,"
_UINT = re.compile(rb"0|[1-9][0-9]{0,9}")  # canonical decimal: no sign, no leading zeros
_SINT = re.compile(rb"0|-?[1-9][0-9]{0,9}")  # canonical decimal: no "+", no "-0", no leading zeros
_HEX2 = re.compile(rb"[0-9A-F]{2}")  # upper case only: one spelling per checksum


class EncoderProtocolError(DeviceError):
    """A line that is not exactly a valid encoder line (the message says what is wrong)."""


@dataclass(frozen=True, slots=True)
class EncoderLine:
    """The fields of one valid line.

    Attributes
    ----------
    seq : int
        Sample number, uint32, +1 per sample period, wrapping at 2**32 [-].
    t_us : int
        Device time of the sample, uint32, wrapping at 2**32 (71.6 min) [us].
    count : int
        Quadrature count (every edge of both channels, X4), int32 [counts].
    flags : int
        ``FLAG_*`` bits [-].
    torque_raw : int or None
        Torque ADC reading, int32 [ADC counts]; None if the firmware sends no torque field.
    """

    seq: int
    t_us: int
    count: int
    flags: int
    torque_raw: int | None = None


def _crc8_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_TABLE = _crc8_table()
#: Each byte with bit 7 set or cleared to give it odd parity (an ASCII character as a 7O1 UART sends it).
_ODD_PARITY = tuple(b if bin(b).count("1") % 2 else b ^ 0x80 for b in range(256))


def crc8(data: bytes) -> int:
    """The line checksum: CRC-8/SMBUS (polynomial 0x07, initial value 0, not reflected, no final XOR) of
    ``data`` with each byte first given odd parity in bit 7.

    The parity bit makes every inserted or deleted character change the parity of the checked bits, which a
    CRC whose polynomial has the factor x + 1 (0x07 has) always detects; a plain CRC-8 misses about one such
    change in 280. Substitutions within 8 bits are caught by the CRC itself.

    Parameters
    ----------
    data : bytes
        The characters between ``$`` and ``*`` of a line [bytes].

    Returns
    -------
    int
        The checksum, 0..255.
    """
    crc = 0
    table, odd = _CRC8_TABLE, _ODD_PARITY
    for b in data:
        crc = table[crc ^ odd[b]]
    return crc


def _check_range(name: str, value: int, lo: int, hi: int) -> None:
    if not (isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi):
        raise EncoderProtocolError(f"`{name}` must be an integer in [{lo}, {hi}], got {value!r}")


def format_line(seq: int, t_us: int, count: int, flags: int = 0, torque_raw: int | None = None) -> bytes:
    """One encoder line, terminator included (what the firmware sends).

    Parameters
    ----------
    seq : int
        Sample number, 0..2**32-1 [-].
    t_us : int
        Device time, 0..2**32-1 [us].
    count : int
        Quadrature count, -2**31..2**31-1 [counts].
    flags : int
        ``FLAG_*`` bits, within :data:`FLAGS_KNOWN` [-].
    torque_raw : int or None
        Torque ADC reading, -2**31..2**31-1 [ADC counts]; None: no torque field.

    Returns
    -------
    bytes
        ``$ENC,...*CC\\r\\n``.

    Raises
    ------
    EncoderProtocolError
        If a field is outside its range.
    """
    _check_range("seq", seq, 0, _U32 - 1)
    _check_range("t_us", t_us, 0, _U32 - 1)
    _check_range("count", count, _I32_MIN, _I32_MAX)
    _check_range("flags", flags, 0, FLAGS_KNOWN)
    payload = f"ENC,{seq},{t_us},{count},{flags}"
    if torque_raw is not None:
        _check_range("torque_raw", torque_raw, _I32_MIN, _I32_MAX)
        payload += f",{torque_raw}"
    body = payload.encode("ascii")
    return b"$" + body + b"*%02X\r\n" % crc8(body)


def _field(raw: bytes, grammar: re.Pattern[bytes], name: str, lo: int, hi: int) -> int:
    if grammar.fullmatch(raw) is None:
        raise EncoderProtocolError(f"field `{name}` is not a canonical decimal integer: {raw[:16]!r}")
    value = int(raw)
    if not lo <= value <= hi:
        raise EncoderProtocolError(f"field `{name}` = {value} is outside [{lo}, {hi}]")
    return value


def parse_line(line: bytes) -> EncoderLine:
    """Check one line (terminator included) and return its fields.

    A line is valid only if it is exactly what :func:`format_line` writes for some fields: the prefix, 4 or 5
    canonical decimal fields in range, no reserved flag bit, the CRC-8 as two upper-case hex digits, and
    ``\\r\\n``. So any change of one character (substituted, inserted or deleted) is rejected.

    Parameters
    ----------
    line : bytes
        One line as received, ending in ``\\r\\n`` [bytes].

    Returns
    -------
    EncoderLine
        The fields.

    Raises
    ------
    EncoderProtocolError
        On anything else (and never another exception).
    """
    if not isinstance(line, (bytes, bytearray)):
        raise EncoderProtocolError(f"a line is bytes, got {type(line).__name__}")
    n = len(line)
    if n > MAX_LINE_BYTES:
        raise EncoderProtocolError(f"line of {n} bytes is longer than {MAX_LINE_BYTES}")
    if not line.isascii():
        raise EncoderProtocolError("line contains non-ASCII bytes")
    if not line.startswith(_PREFIX):
        raise EncoderProtocolError(f"line does not start with {_PREFIX!r}: {bytes(line[:8])!r}")
    if n < 11 or not line.endswith(b"\r\n") or line[n - 5] != 0x2A:  # 0x2A = "*"
        raise EncoderProtocolError("line does not end in '*CC\\r\\n'")
    body, check = bytes(line[1 : n - 5]), bytes(line[n - 4 : n - 2])
    if _HEX2.fullmatch(check) is None:
        raise EncoderProtocolError(f"checksum {check!r} is not two upper-case hex digits")
    expected = crc8(body)
    if int(check, 16) != expected:
        raise EncoderProtocolError(f"bad checksum {check.decode()} (computed {expected:02X})")
    fields = body.split(b",")
    if len(fields) not in (5, 6):
        raise EncoderProtocolError(f"line has {len(fields) - 1} fields, expected 4 or 5")
    seq = _field(fields[1], _UINT, "seq", 0, _U32 - 1)
    t_us = _field(fields[2], _UINT, "t_us", 0, _U32 - 1)
    count = _field(fields[3], _SINT, "count", _I32_MIN, _I32_MAX)
    flags = _field(fields[4], _UINT, "flags", 0, 255)
    if flags & ~FLAGS_KNOWN:
        raise EncoderProtocolError(f"flags {flags:#04x} set reserved bits (another protocol version?)")
    torque = _field(fields[5], _SINT, "torque_raw", _I32_MIN, _I32_MAX) if len(fields) == 6 else None
    return EncoderLine(seq, t_us, count, flags, torque)


def count_to_angle_rad(count: int, counts_per_rev: int, offset_deg: float = 0.0, invert: bool = False) -> float:
    """Knee angle of an encoder count.

    Parameters
    ----------
    count : int
        Quadrature count [counts].
    counts_per_rev : int
        Counts per revolution of the knee axis (X4: 4 x lines per revolution x gear ratio) [counts].
    offset_deg : float
        Knee angle at count 0 [deg].
    invert : bool
        True if the count decreases as the knee flexes.

    Returns
    -------
    float
        Knee flexion angle, 0 at full extension [rad].
    """
    sign = -1.0 if invert else 1.0
    return math.radians(offset_deg) + sign * (2.0 * math.pi) * count / counts_per_rev


def angle_to_count(angle_rad: float, counts_per_rev: int, offset_deg: float = 0.0, invert: bool = False) -> int:
    """The count an ideal encoder shows at a knee angle (nearest count; the inverse of
    :func:`count_to_angle_rad`).

    Parameters
    ----------
    angle_rad : float
        Knee flexion angle [rad].
    counts_per_rev : int
        Counts per revolution of the knee axis [counts].
    offset_deg : float
        Knee angle at count 0 [deg].
    invert : bool
        True if the count decreases as the knee flexes.

    Returns
    -------
    int
        The count [counts].
    """
    sign = -1.0 if invert else 1.0
    return round(sign * (angle_rad - math.radians(offset_deg)) * counts_per_rev / (2.0 * math.pi))


class SerialEncoder:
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
      event (see :meth:`drain_events`); nothing is interpolated.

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

    def __init__(self, port: str, *, counts_per_rev: int, offset_deg: float = 0.0, invert: bool = False,
                 torque_Nm_per_count: float | None = None, torque_offset_counts: float = 0.0,
                 stale_after_s: float = 0.05, baud: int = BAUD, read_timeout_s: float = 0.01,
                 max_events: int = 1000) -> None:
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
        #: Valid lines received [-].
        self.lines = 0
        #: Lines rejected by :func:`parse_line`, and stretches of bytes without a line end [-].
        self.bad_lines = 0
        #: Sequence gaps seen [-].
        self.gaps = 0
        #: Sample numbers missing in those gaps [-].
        self.lost_samples = 0
        #: Events not kept because ``max_events`` were waiting [-].
        self.events_dropped = 0
        self._events: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._serial: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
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
            If pyserial is missing or the port cannot be opened (the message names the port).
        """
        if self._thread is not None:
            return
        try:
            import serial
        except ImportError as e:  # pragma: no cover - pyserial is a dependency
            raise DeviceError("the serial encoder needs pyserial: pip install pyserial") from e
        try:
            port = serial.serial_for_url(self.port, baudrate=self.baud, timeout=self.read_timeout_s,
                                         write_timeout=0.1, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as e:
            raise DeviceError(f"cannot open the encoder port {self.port!r}: {e}") from e
        try:
            port.reset_input_buffer()  # lines buffered before the port was opened are old
        except (serial.SerialException, OSError) as e:
            port.close()
            raise DeviceError(f"cannot flush the encoder port {self.port!r}: {e}") from e
        self._serial = port
        self._stop.clear()
        self._reset_state()
        self._thread = threading.Thread(target=self._run, name=f"SerialEncoder({self.port})", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the reader thread and close the port (safe to call more than once).

        Raises
        ------
        DeviceError
            If the reader thread did not stop within a second (the port is closed anyway).
        """
        thread, self._thread = self._thread, None
        self._stop.set()
        stuck = False
        if thread is not None:
            thread.join(timeout=self.read_timeout_s + 1.0)
            stuck = thread.is_alive()
        if self._serial is not None:
            try:
                self._serial.close()
            finally:
                self._serial = None
        if stuck:
            raise DeviceError(f"the encoder reader thread on {self.port!r} did not stop within 1 s")

    def __enter__(self) -> SerialEncoder:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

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

    def drain_events(self) -> list[dict[str, Any]]:
        """The events recorded since the last call, oldest first, for the rig to copy to the log.

        Returns
        -------
        list of dict
            Each ``{"kind": ..., "detail": ..., "t_host_s": ...}``; kinds: ``sensor_gap`` (lines lost),
            ``sensor_garbled`` (a line rejected), ``sensor_flag`` (an error flag rose), ``sensor_repeat`` (the
            same sample number again), ``sensor_reset`` (the device restarted: angle NaN until a zero),
            ``sensor_port`` (the port failed: the stream stops).
        """
        with self._lock:
            events, self._events = self._events, []
        return events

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
            except Exception as e:  # SerialException or OSError: the port is gone
                with self._lock:
                    self._event("sensor_port", f"encoder port {self.port!r} failed: {e}; no more samples",
                                time.monotonic())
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
                    self._event("sensor_reset", f"encoder restarted (sample {prev.seq} then {line.seq}, flags "
                                                f"{prev.flags:#04x} then {line.flags:#04x}): count reference lost, "
                                                "angle invalid until zeroed", t_host)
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


class EncoderTorque:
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

