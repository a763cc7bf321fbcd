"""Byte stuffing, checksums and frame splitting shared by the ScienceMode2 and ScienceMode4 emulators.

Both protocols frame a packet as ``F0 ... 0F`` and escape a payload byte equal to ``F0``, ``0F`` or ``81`` as
``81, byte ^ 55``. Written from the protocol descriptions (ScienceMode2 v1.24, section 2.2) and from what the
``science-mode-4`` package puts on the wire.
"""

from __future__ import annotations

START = 0xF0
STOP = 0x0F
ESC = 0x81
KEY = 0x55
SPECIAL = frozenset((START, STOP, ESC))


class StuffingError(ValueError):
    """An escape byte that is not followed by an escaped special byte (or ends the payload)."""


def stuff(raw: bytes) -> bytes:
    """Escape every special byte of ``raw``."""
    out = bytearray()
    for b in raw:
        if b in SPECIAL:
            out += bytes((ESC, b ^ KEY))
        else:
            out.append(b)
    return bytes(out)


def stuffed_byte(value: int) -> bytes:
    """One byte sent always escaped (the checksum and length fields): ``81, value ^ 55``."""
    return bytes((ESC, (value & 0xFF) ^ KEY))


def unstuff(stuffed: bytes) -> bytes:
    """Undo :func:`stuff`; raise :class:`StuffingError` on a dangling escape or an escape of a plain byte."""
    out = bytearray()
    i = 0
    while i < len(stuffed):
        b = stuffed[i]
        if b == ESC:
            if i + 1 >= len(stuffed):
                raise StuffingError("escape byte at the end of the payload")
            v = stuffed[i + 1] ^ KEY
            if v not in SPECIAL:
                raise StuffingError(f"escape of a plain byte 0x{v:02X}")
            out.append(v)
            i += 2
        elif b in (START, STOP):
            raise StuffingError(f"raw 0x{b:02X} inside the payload")
        else:
            out.append(b)
            i += 1
    return bytes(out)


def crc8(data: bytes) -> int:
    """CRC-8, polynomial 0x07, initial value 0, no reflection, no final XOR."""
    crc = 0
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def crc16_xmodem(data: bytes) -> int:
    """CRC-16/XMODEM: polynomial 0x1021, initial value 0, no reflection, no final XOR."""
    crc = 0
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


class FrameSplitter:
    """Cuts a byte stream into candidate frames ``F0 ... 0F``.

    The byte after an escape byte ``81`` is taken literally: the checksum and length fields are always sent as
    ``81, value ^ 55``, which puts a raw ``F0`` or ``0F`` on the wire when the value is ``A5`` or ``5A``.
    Bytes outside a frame are dropped (counted in :attr:`noise_bytes`); a second ``F0`` before the ``0F``
    drops what came before it (counted in :attr:`broken_frames`), as the RehaStim 2 does; a frame longer than
    ``max_len`` bytes is dropped too.
    """

    def __init__(self, max_len: int = 512) -> None:
        self._buf = bytearray()
        self._in_frame = False
        self._escaped = False
        self.max_len = max_len
        self.noise_bytes = 0
        self.broken_frames = 0

    def feed(self, data: bytes) -> list[bytes]:
        """Add ``data``; return the complete frames it finished, each from ``F0`` to ``0F`` inclusive."""
        frames: list[bytes] = []
        for b in data:
            if not self._in_frame:
                if b == START:
                    self._in_frame = True
                    self._escaped = False
                    self._buf = bytearray((b,))
                else:
                    self.noise_bytes += 1
                continue
            if self._escaped:  # the byte after an escape is literal, even F0 or 0F
                self._escaped = False
                self._buf.append(b)
            elif b == START:
                self.broken_frames += 1
                self._buf = bytearray((b,))
                continue
            else:
                self._buf.append(b)
                if b == ESC:
                    self._escaped = True
                elif b == STOP:
                    frames.append(bytes(self._buf))
                    self._in_frame = False
                    self._buf = bytearray()
                    continue
            if len(self._buf) > self.max_len:
                self.broken_frames += 1
                self._in_frame = False
                self._escaped = False
                self._buf = bytearray()
        return frames
