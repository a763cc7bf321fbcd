"""ScienceMode2 (RehaStim 2) framing: byte stuffing, CRC-8, one frame, a stream decoder; the command numbers
and the decoders of what the device sends (sections 3, 4 and 5.1).

Facts from the public "ScienceMode2 – Description and Protocol" v1.24 (Hasomed, 2012-12-12), section 2.2
"Packet Structure" (tables 5 and 6) and section 4 "The First Bytes":

* a frame is ``F0 | 81 CRC^55 | 81 LEN^55 | stuffed payload | 0F``; the payload is the packet number, the
  command and the command data (fewer than 61 bytes);
* every payload byte equal to a constant of table 6 other than the stuffing key (``F0``, ``0F``, ``81``) is sent
  as ``81, byte ^ 55``; the checksum and the length are always sent that way (two bytes each, whatever their
  value, so the byte after such an ``81`` may itself be ``0F`` or ``F0``);
* CRC-8 (polynomial x^8 + x^2 + x + 1, 0x07, initial value 0) and LEN are computed over the *stuffed* payload,
  packet number included (the packet number is stuffed like any other payload byte).

:class:`FrameDecoder` parses by position (start byte, the two checksum bytes, the two length bytes, exactly LEN
payload bytes, the stop byte), never by looking for the next ``0F``; whatever is not a valid frame is dropped
and counted, and it resynchronises at the next ``F0``.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

from ..errors import InputError
from ._crc import crc8_with_table
from .base import DeviceError

__all__ = [
    "Command",
    "StimulationMode",
    "ACK_RESULTS",
    "STIMULATION_ERRORS",
    "ack_result",
    "describe_result",
    "decode_stimulation_mode",
    "decode_stimulation_error",
    "START",
    "STOP",
    "ESCAPE",
    "KEY",
    "MAX_DATA_BYTES",
    "ScienceMode2Error",
    "Packet",
    "crc8",
    "stuff",
    "unstuff",
    "encode_frame",
    "decode_frame",
    "FrameDecoder",
]

#: Start byte, stop byte, stuffing byte and stuffing key (table 6).
START, STOP, ESCAPE, KEY = 0xF0, 0x0F, 0x81, 0x55
_SPECIAL = (START, STOP, ESCAPE)
#: Most command data bytes in one packet (table 5: "< 61 Byte").
MAX_DATA_BYTES = 60
#: Longest stuffed payload: packet number, command and data, every byte escaped.
_MAX_STUFFED = 2 * (2 + MAX_DATA_BYTES)
_HEADER = 5  # F0 81 crc 81 len


class ScienceMode2Error(DeviceError):
    """Bytes that are not a valid ScienceMode2 frame or payload where one was required (the message says
    what is wrong), or a RehaStim 2 used out of order."""


@dataclass(frozen=True)
class Packet:
    """One decoded ScienceMode2 packet.

    Attributes
    ----------
    number : int
        Packet number [0, 255]: the PC's, echoed in an acknowledgement, or the device's own counter.
    command : int
        Command number [0, 255] (see :class:`Command`).
    data : bytes
        Command data, unstuffed.
    """

    number: int
    command: int
    data: bytes = b""


class Command(IntEnum):
    """ScienceMode2 command numbers used with the stimulator (sections 3.1–3.3; the MOTOmed ones are left
    out). An acknowledgement is its command's number plus one."""

    Init = 1
    InitAck = 2
    UnknownCommand = 3
    Watchdog = 4
    GetStimulationMode = 10
    GetStimulationModeAck = 11
    InitChannelListMode = 30
    InitChannelListModeAck = 31
    StartChannelListMode = 32
    StartChannelListModeAck = 33
    StopChannelListMode = 34
    StopChannelListModeAck = 35
    SinglePulse = 36
    SinglePulseAck = 37
    StimulationError = 38


class StimulationMode(IntEnum):
    """The stimulation mode in a GetStimulationModeAck (section 4.2)."""

    Start = 0
    Initialised = 1
    Started = 2


#: Result byte of an acknowledgement (signed), and its meaning (sections 4.1–4.3 and 5.1).
ACK_RESULTS: dict[int, str] = {
    0: "ok",
    -1: "transfer error",
    -2: "parameter error",
    -3: "wrong mode",
    -5: "incompatible protocol version",
    -8: "busy",
}
#: Error byte of a StimulationError packet (signed) -> (fault kind, meaning) (section 4.3).
STIMULATION_ERRORS: dict[int, tuple[str, str]] = {
    -1: ("emergency_switch", "emergency switch pressed or not connected"),
    -2: ("electrode", "electrode error"),
    -3: ("module", "stimulation module error"),
}


def _signed(byte: int) -> int:
    return byte - 256 if byte > 127 else byte


def describe_result(code: int) -> str:
    """The meaning of an acknowledgement's result byte (see :data:`ACK_RESULTS`).

    Parameters
    ----------
    code : int
        The signed result [-128, 127].

    Returns
    -------
    str
        E.g. "parameter error".
    """
    return ACK_RESULTS.get(code, f"unknown result {code}")


def ack_result(packet: Packet) -> int:
    """The signed result byte of an acknowledgement (0 = ok; see :data:`ACK_RESULTS`).

    Parameters
    ----------
    packet : Packet
        An acknowledgement (InitChannelListModeAck, StartChannelListModeAck, ...).

    Returns
    -------
    int
        The result, in [-128, 127].
    """
    if not packet.data:
        raise ScienceMode2Error(f"ScienceMode2: acknowledgement {packet.command} without a result byte")
    return _signed(packet.data[0])


def decode_stimulation_mode(packet: Packet) -> tuple[int, StimulationMode | None]:
    """Result and mode of a GetStimulationModeAck (section 4.2: the mode byte follows only a zero result).

    Parameters
    ----------
    packet : Packet
        A GetStimulationModeAck.

    Returns
    -------
    tuple of (int, StimulationMode or None)
        The result and, if it is 0, the mode.
    """
    result = ack_result(packet)
    if result != 0:
        return result, None
    if len(packet.data) < 2 or packet.data[1] not in tuple(StimulationMode):
        raise ScienceMode2Error(f"ScienceMode2: GetStimulationModeAck with bad mode data {packet.data.hex()}")
    return result, StimulationMode(packet.data[1])


def decode_stimulation_error(packet: Packet) -> tuple[str, str]:
    """Fault kind and meaning of a StimulationError packet (section 4.3; it names no channel).

    Parameters
    ----------
    packet : Packet
        A StimulationError.

    Returns
    -------
    tuple of (str, str)
        The :data:`~fesmpc.devices.base.FAULT_KINDS` entry and the meaning; an unknown code is "module".
    """
    code = ack_result(packet)
    return STIMULATION_ERRORS.get(code, ("module", f"stimulation error {code}"))


def crc8(data: bytes) -> int:
    """CRC-8 of ``data`` as ScienceMode2 computes it (polynomial 0x07, initial value 0, not reflected, no final
    XOR).

    Parameters
    ----------
    data : bytes
        The stuffed payload (packet number, command, data).

    Returns
    -------
    int
        The checksum [0, 255].
    """
    return crc8_with_table(bytes(data))


def stuff(data: bytes) -> bytes:
    """Escape every ``F0``, ``0F`` and ``81`` in ``data`` as ``81, byte ^ 55``.

    Parameters
    ----------
    data : bytes
        Unstuffed bytes.

    Returns
    -------
    bytes
        The stuffed bytes (contain no raw ``F0`` or ``0F``, and ``81`` only as an escape).
    """
    out = bytearray()
    for byte in bytes(data):
        if byte in _SPECIAL:
            out += bytes((ESCAPE, byte ^ KEY))
        else:
            out.append(byte)
    return bytes(out)


def _unstuff(data: bytes) -> tuple[bytes | None, str]:
    """Strict inverse of :func:`stuff`: ``(bytes, "")``, or ``(None, reason)`` for bytes :func:`stuff` cannot
    produce."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        byte = data[i]
        if byte in (START, STOP):
            return None, f"raw byte 0x{byte:02X} inside the payload at offset {i}"
        if byte == ESCAPE:
            if i + 1 >= n:
                return None, "escape byte 0x81 at the end of the payload"
            value = data[i + 1] ^ KEY
            if value not in _SPECIAL:
                return None, f"bad escape 81 {data[i + 1]:02X} at offset {i} (escapes only F0, 0F, 81)"
            out.append(value)
            i += 2
        else:
            out.append(byte)
            i += 1
    return bytes(out), ""


def unstuff(data: bytes) -> bytes:
    """Undo :func:`stuff`, strictly.

    Parameters
    ----------
    data : bytes
        Stuffed bytes.

    Returns
    -------
    bytes
        The original bytes.

    Raises
    ------
    ScienceMode2Error
        If ``data`` contains a raw ``F0`` or ``0F``, an escape at its end, or an escape of a byte other than
        ``F0``, ``0F``, ``81``.
    """
    out, reason = _unstuff(bytes(data))
    if out is None:
        raise ScienceMode2Error(f"ScienceMode2: cannot unstuff: {reason}")
    return out


def encode_frame(packet_number: int, command: int, data: bytes = b"") -> bytes:
    """One complete ScienceMode2 frame.

    Parameters
    ----------
    packet_number : int
        Packet number [0, 255] (stuffed like the rest of the payload).
    command : int
        Command number [0, 255].
    data : bytes
        Command data, unstuffed (at most :data:`MAX_DATA_BYTES` bytes).

    Returns
    -------
    bytes
        ``F0 81 CRC^55 81 LEN^55 <stuffed packet number, command, data> 0F``.
    """
    for field, value in (("packet_number", packet_number), ("command", command)):
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 255:
            raise InputError(f"ScienceMode2 frame: {field} must be an integer in [0, 255], got {value!r}")
    data = bytes(data)
    if len(data) > MAX_DATA_BYTES:
        raise InputError(f"ScienceMode2 frame: data must be at most {MAX_DATA_BYTES} bytes, got {len(data)}")
    payload = stuff(bytes((packet_number, command)) + data)
    return bytes((START, ESCAPE, crc8(payload) ^ KEY, ESCAPE, len(payload) ^ KEY)) + payload + bytes((STOP,))


_OK, _MORE, _BAD = 0, 1, 2


def _parse_at(buf: bytes | bytearray, i: int) -> tuple[int, Packet | None, int, str]:
    """Parse the frame whose start byte is ``buf[i]``, by position.

    Returns ``(status, packet, end, reason)``: ``_OK`` with the packet and the index after its stop byte;
    ``_MORE`` if the bytes so far are a valid beginning of a frame; ``_BAD`` with the reason.
    """
    n = len(buf)
    if i + 1 < n and buf[i + 1] != ESCAPE:
        return _BAD, None, i, f"byte 0x{buf[i + 1]:02X} where the checksum's escape 0x81 belongs"
    if i + 3 < n and buf[i + 3] != ESCAPE:
        return _BAD, None, i, f"byte 0x{buf[i + 3]:02X} where the length's escape 0x81 belongs"
    if i + _HEADER > n:
        return _MORE, None, i, ""
    length = buf[i + 4] ^ KEY
    if not 2 <= length <= _MAX_STUFFED:
        return _BAD, None, i, f"length {length} outside [2, {_MAX_STUFFED}]"
    p0, p1 = i + _HEADER, i + _HEADER + length
    payload = bytes(buf[p0 : min(p1, n)])
    if p1 >= n:  # incomplete: fail early if what has come cannot begin a stuffed payload
        body = payload[:-1] if payload.endswith(bytes((ESCAPE,))) else payload  # an escape awaiting its value
        prefix, reason = _unstuff(body)
        return (_MORE, None, i, "") if prefix is not None else (_BAD, None, i, f"frame cut short: {reason}")
    if buf[p1] != STOP:
        return _BAD, None, i, f"byte 0x{buf[p1]:02X} where the stop byte 0x0F belongs (bad length?)"
    crc = buf[i + 2] ^ KEY
    if crc8(payload) != crc:
        return _BAD, None, i, f"checksum 0x{crc:02X} but the payload's is 0x{crc8(payload):02X}"
    raw, reason = _unstuff(payload)
    if raw is None:
        return _BAD, None, i, reason
    if len(raw) < 2 or len(raw) > 2 + MAX_DATA_BYTES:
        return _BAD, None, i, f"payload of {len(raw)} bytes"
    return _OK, Packet(raw[0], raw[1], raw[2:]), p1 + 1, ""


def decode_frame(frame: bytes) -> Packet:
    """Decode exactly one frame.

    Parameters
    ----------
    frame : bytes
        The frame, from its start byte to its stop byte, nothing before or after.

    Returns
    -------
    Packet
        The packet it carries.

    Raises
    ------
    ScienceMode2Error
        If ``frame`` is not exactly one valid frame (the message says what is wrong); no other exception.
    """
    try:
        buf = bytes(frame)
    except TypeError as exc:
        raise ScienceMode2Error(f"ScienceMode2: frame must be bytes, got {type(frame).__name__}") from exc
    if not buf or buf[0] != START:
        raise ScienceMode2Error("ScienceMode2: a frame must begin with the start byte 0xF0")
    status, packet, end, reason = _parse_at(buf, 0)
    if status == _MORE:
        raise ScienceMode2Error(f"ScienceMode2: frame incomplete ({len(buf)} bytes)")
    if status == _BAD or packet is None:
        raise ScienceMode2Error(f"ScienceMode2: bad frame: {reason}")
    if end != len(buf):
        raise ScienceMode2Error(f"ScienceMode2: {len(buf) - end} bytes after the stop byte")
    return packet


class FrameDecoder:
    """Turns a byte stream from the device into packets; never raises on bad bytes.

    Garbage, and frames with a bad checksum, length, escape or stop byte are dropped and counted; it
    resynchronises at the next start byte (trying each ``F0`` after a bad frame's start, so a good frame that
    began inside a bad one is still found). At most one incomplete frame (< 140 bytes) is kept between calls.

    Attributes
    ----------
    errors : int
        Bad frames and runs of garbage dropped so far.
    dropped_bytes : int
        Bytes dropped so far.
    last_error : str
        Why the last bad frame was dropped ("" if none was; garbage between frames is only counted).
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.errors = 0
        self.dropped_bytes = 0
        self.last_error = ""

    def reset(self) -> None:
        """Forget any incomplete frame (the counters are kept)."""
        self._buf.clear()

    def feed(self, chunk: bytes) -> list[Packet]:
        """Add bytes received from the device and return the complete, valid packets among them.

        Parameters
        ----------
        chunk : bytes
            Bytes as read from the port (any split: one byte, several frames, garbage).

        Returns
        -------
        list of Packet
            The packets completed by this chunk, in order.
        """
        try:
            self._buf += bytes(chunk)
        except TypeError as exc:
            raise ScienceMode2Error(f"ScienceMode2: chunk must be bytes, got {type(chunk).__name__}") from exc
        buf, out, i = self._buf, [], 0
        while i < len(buf):
            j = buf.find(START, i)
            if j < 0:
                self._drop(len(buf) - i)
                i = len(buf)
                break
            if j > i:
                self._drop(j - i)
            status, packet, end, reason = _parse_at(buf, j)
            if status == _OK and packet is not None:
                out.append(packet)
                i = end
            elif status == _MORE:
                i = j
                break
            else:
                self._drop(1, reason)
                i = j + 1
        del buf[:i]
        return out

    def _drop(self, count: int, reason: str = "") -> None:
        self.errors += 1
        self.dropped_bytes += count
        if reason:
            self.last_error = reason
