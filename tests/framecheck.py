"""Independent checks of ScienceMode2 and ScienceMode4 frames, written from the specifications only.

Nothing here imports the emulators or the drivers: a test runs every frame a driver sent (the emulators record
them raw) through :func:`check_sm2_frame` or :func:`check_sm4_frame`, which raise ``AssertionError`` with a
precise message on the first thing that is not as specified. :func:`make_sm2_frame` and :func:`make_sm4_frame`
build frames the same way, for tests that speak to an emulator by hand.

ScienceMode2 (RehaStim 2, protocol description v1.24, section 2.2)::

    F0 | 81 crc^55 | 81 len^55 | stuffed(packet number, command, data) | 0F

CRC-8 (x^8 + x^2 + x + 1, initial value 0) and LEN are both of the *stuffed* payload; both are always sent as an
escape pair. ScienceMode4 (P24; as the ``science-mode-4`` package builds it)::

    F0 | 81 lenH^55 | 81 lenL^55 | 81 crcH^55 | 81 crcL^55 | stuffed(word, data) | 0F

where ``word`` is the big-endian 16-bit ``packet number << 10 | command``, the CRC is CRC-16/XMODEM of the stuffed
payload and LEN is the length of the whole frame (stuffed payload + 10). In both a payload byte F0, 0F or 81 is
sent as ``81, byte ^ 55`` and no raw F0, 0F or 81 may appear in the payload; the header fields are always sent
as ``81, value ^ 55``, whatever the value, so a value of A5 or 5A puts a raw F0 or 0F right after an ``81``
there (a reader must take the byte after ``81`` literally).
"""

from __future__ import annotations

__all__ = ["check_sm2_frame", "check_sm4_frame", "make_sm2_frame", "make_sm4_frame", "split_frames"]

_SPECIAL = (0xF0, 0x0F, 0x81)


def _crc8_poly07(data: bytes) -> int:
    register = 0
    for byte in data:
        for bit in range(7, -1, -1):
            top = (register >> 7) & 1
            register = (register << 1) & 0xFF
            if top ^ ((byte >> bit) & 1):
                register ^= 0x07
    return register


def _crc16_xmodem(data: bytes) -> int:
    register = 0
    for byte in data:
        for bit in range(7, -1, -1):
            top = (register >> 15) & 1
            register = (register << 1) & 0xFFFF
            if top ^ ((byte >> bit) & 1):
                register ^= 0x1021
    return register


def _escape(raw: bytes) -> bytes:
    out = bytearray()
    for byte in raw:
        out += bytes((0x81, byte ^ 0x55)) if byte in _SPECIAL else bytes((byte,))
    return bytes(out)


def _unescape_payload(frame: bytes, first: int, proto: str) -> bytes:
    """Unstuff frame[first:-1], asserting every escape is well formed and no raw F0/0F/81 is left."""
    out = bytearray()
    i = first
    end = len(frame) - 1
    while i < end:
        byte = frame[i]
        if byte in (0xF0, 0x0F):
            raise AssertionError(
                f"{proto}: byte {i} is a raw 0x{byte:02X} inside the frame "
                f"(must be sent as 81 {byte ^ 0x55:02X}): {frame.hex(' ')}"
            )
        if byte == 0x81:
            if i + 1 >= end:
                raise AssertionError(f"{proto}: escape byte 81 at byte {i} has nothing after it: {frame.hex(' ')}")
            value = frame[i + 1] ^ 0x55
            if value not in _SPECIAL:
                raise AssertionError(
                    f"{proto}: byte {i}: 81 {frame[i + 1]:02X} escapes 0x{value:02X}, which "
                    f"needs no escape (a raw 0x81 or a wrong escape): {frame.hex(' ')}"
                )
            out.append(value)
            i += 2
        else:
            out.append(byte)
            i += 1
    return bytes(out)


def _check_ends(frame: bytes, minimum: int, proto: str) -> None:
    if not isinstance(frame, (bytes, bytearray)):
        raise AssertionError(f"{proto}: frame must be bytes, got {type(frame).__name__}")  # noqa: TRY004
    if len(frame) < minimum:
        raise AssertionError(
            f"{proto}: frame of {len(frame)} bytes is shorter than the minimum {minimum}: {bytes(frame).hex(' ')}"
        )
    if frame[0] != 0xF0:
        raise AssertionError(f"{proto}: first byte is 0x{frame[0]:02X}, not the start byte F0: {frame.hex(' ')}")
    if frame[-1] != 0x0F:
        raise AssertionError(f"{proto}: last byte is 0x{frame[-1]:02X}, not the stop byte 0F: {frame.hex(' ')}")


def _header_field(frame: bytes, index: int, name: str, proto: str) -> int:
    if frame[index] != 0x81:
        raise AssertionError(
            f"{proto}: {name} at byte {index} is not sent stuffed (0x{frame[index]:02X} where "
            f"the escape byte 81 must be): {frame.hex(' ')}"
        )
    return frame[index + 1] ^ 0x55


def check_sm2_frame(frame: bytes) -> tuple[int, int, bytes]:
    """Check one ScienceMode2 frame exactly as specified.

    Parameters
    ----------
    frame : bytes
        The frame, from start byte to stop byte.

    Returns
    -------
    tuple
        (packet number, command, data), unstuffed.

    Raises
    ------
    AssertionError
        Naming the first byte or field that is wrong (start/stop byte, unstuffed header field, raw special
        byte or bad escape, LEN, CRC).
    """
    proto = "ScienceMode2"
    frame = bytes(frame)
    _check_ends(frame, 8, proto)
    crc = _header_field(frame, 1, "checksum", proto)
    length = _header_field(frame, 3, "length", proto)
    stuffed = frame[5:-1]
    payload = _unescape_payload(frame, 5, proto)
    if length != len(stuffed):
        raise AssertionError(
            f"{proto}: LEN is {length} but the stuffed payload has {len(stuffed)} bytes: {frame.hex(' ')}"
        )
    expected = _crc8_poly07(stuffed)
    if crc != expected:
        raise AssertionError(
            f"{proto}: CRC is 0x{crc:02X}, the stuffed payload's CRC-8 is 0x{expected:02X}: {frame.hex(' ')}"
        )
    if len(payload) < 2:
        raise AssertionError(f"{proto}: payload of {len(payload)} bytes has no packet number and command")
    return payload[0], payload[1], payload[2:]


def check_sm4_frame(frame: bytes) -> tuple[int, int, bytes]:
    """Check one ScienceMode4 frame exactly as specified.

    Parameters
    ----------
    frame : bytes
        The frame, from start byte to stop byte.

    Returns
    -------
    tuple
        (command, packet number, data), unstuffed.

    Raises
    ------
    AssertionError
        Naming the first byte or field that is wrong.
    """
    proto = "ScienceMode4"
    frame = bytes(frame)
    _check_ends(frame, 12, proto)
    length = _header_field(frame, 1, "length high byte", proto) << 8
    length |= _header_field(frame, 3, "length low byte", proto)
    crc = _header_field(frame, 5, "CRC high byte", proto) << 8
    crc |= _header_field(frame, 7, "CRC low byte", proto)
    stuffed = frame[9:-1]
    payload = _unescape_payload(frame, 9, proto)
    if length != len(frame):
        raise AssertionError(
            f"{proto}: LEN is {length} but the frame has {len(frame)} bytes "
            f"(stuffed payload {len(stuffed)} + 10): {frame.hex(' ')}"
        )
    expected = _crc16_xmodem(stuffed)
    if crc != expected:
        raise AssertionError(
            f"{proto}: CRC is 0x{crc:04X}, the stuffed payload's CRC-16/XMODEM is 0x{expected:04X}: {frame.hex(' ')}"
        )
    if len(payload) < 2:
        raise AssertionError(f"{proto}: payload of {len(payload)} bytes has no command word")
    word = payload[0] << 8 | payload[1]
    return word & 0x3FF, word >> 10, payload[2:]


def make_sm2_frame(number: int, command: int, data: bytes = b"") -> bytes:
    """Build a ScienceMode2 frame (``number``: packet number 0-255; ``command``: 0-255; ``data``: bytes)."""
    stuffed = _escape(bytes((number, command)) + bytes(data))
    return b"\xf0" + bytes((0x81, _crc8_poly07(stuffed) ^ 0x55, 0x81, len(stuffed) ^ 0x55)) + stuffed + b"\x0f"


def make_sm4_frame(command: int, number: int, data: bytes = b"") -> bytes:
    """Build a ScienceMode4 frame (``command``: 0-1023; ``number``: packet number 0-63; ``data``: bytes)."""
    stuffed = _escape(((number << 10) | command).to_bytes(2, "big") + bytes(data))
    length, crc = len(stuffed) + 10, _crc16_xmodem(stuffed)
    header = bytes(
        (0x81, (length >> 8) ^ 0x55, 0x81, (length & 0xFF) ^ 0x55, 0x81, (crc >> 8) ^ 0x55, 0x81, (crc & 0xFF) ^ 0x55)
    )
    return b"\xf0" + header + stuffed + b"\x0f"


def split_frames(stream: bytes) -> tuple[list[bytes], bytes, bytes]:
    """Cut a byte stream into ``F0 ... 0F`` pieces (``stream``: bytes), taking the byte after each ``81``
    literally (a stuffed header field of value A5 or 5A is a raw F0 or 0F on the wire).

    Returns
    -------
    tuple
        (complete pieces, bytes outside any piece, the unfinished tail to prepend to the next bytes).
    """
    pieces: list[bytes] = []
    outside = bytearray()
    start = -1
    i = 0
    while i < len(stream):
        byte = stream[i]
        if start < 0:
            if byte == 0xF0:
                start = i
            else:
                outside.append(byte)
        elif byte == 0x81:
            i += 1  # the next byte is literal
        elif byte == 0xF0:
            outside += stream[start:i]
            start = i
        elif byte == 0x0F:
            pieces.append(bytes(stream[start : i + 1]))
            start = -1
        i += 1
    return pieces, bytes(outside), (bytes(stream[start:]) if start >= 0 else b"")
