"""The serial encoder's line protocol (``docs/encoder-protocol.md``): one checked ASCII line per sample::

    $ENC,<seq>,<t_us>,<count>,<flags>[,<torque_raw>]*<CC>\\r\\n

:func:`format_line` writes a line, :func:`parse_line` checks and reads one (raising only
:class:`EncoderProtocolError`); the count-angle conversions. The host side is :mod:`fesmpc.devices.encoder`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from ._crc import crc8_with_table
from .base import DeviceError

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
    return crc8_with_table(bytes(_ODD_PARITY[b] for b in data))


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
