"""The P24's serial link under the ``science-mode-4`` package: a connection that fails fast instead of the
library's 3 s sleep-and-reopen, and a packet buffer that takes only fully checked ScienceMode4 frames (the
library checks the start and stop bytes and the CRC, not the length field or the escapes).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import TypeVar

import serial
from science_mode_4 import SerialPortConnection
from science_mode_4.protocol.packet import Packet
from science_mode_4.protocol.protocol import Protocol
from science_mode_4.utils.packet_buffer import PacketBuffer

from ._crc import crc16_xmodem

try:  # POSIX: a failed tcflush raises termios.error, which is not an OSError
    from termios import error as _TermiosError
except ImportError:  # pragma: no cover - Windows

    class _TermiosError(Exception):  # type: ignore[no-redef]
        """Stand-in where there is no termios."""


__all__ = ["sm4_frame_is_valid"]

_T = TypeVar("_T")

#: Errors a serial port raises when it fails (unplugged, I/O error, closed under us, write timeout).
_SERIAL_ERRORS = (serial.SerialException, OSError, _TermiosError)


class _PortFailure(Exception):
    """The serial port failed inside a library call (raised by :class:`_BoundedSerialConnection`)."""


def sm4_frame_is_valid(frame: bytes) -> bool:
    """Whether ``frame`` is exactly one well-formed ScienceMode4 frame, checked by position: start byte, the
    stuffed length (the whole frame's length) and CRC-16/XMODEM fields (each ``81, value ^ 55``), a stuffed
    payload (no raw ``F0``, ``0F`` or ``81`` except as an escape of one of them) of at least the two bytes of
    command and number, and the stop byte.

    The library checks only the start and stop bytes and the CRC: a frame with a wrong length field (or a broken
    escape) would be taken as an answer. The P24 driver accepts only what passes this check.

    Parameters
    ----------
    frame : bytes
        Candidate frame, from its start byte to its stop byte [bytes].
    """
    if len(frame) < 12 or frame[0] != 0xF0 or frame[-1] != 0x0F or any(frame[i] != 0x81 for i in (1, 3, 5, 7)):
        return False
    length = (frame[2] ^ 0x55) << 8 | (frame[4] ^ 0x55)
    crc = (frame[6] ^ 0x55) << 8 | (frame[8] ^ 0x55)
    body = frame[9:-1]
    if length != len(frame) or crc != crc16_xmodem(body):
        return False
    i, n = 0, 0
    while i < len(body):
        b = body[i]
        if b in (0xF0, 0x0F):
            return False
        if b == 0x81:
            if i + 1 >= len(body) or body[i + 1] ^ 0x55 not in (0xF0, 0x0F, 0x81):
                return False
            i += 2
        else:
            i += 1
        n += 1
    return n >= 2


class _StrictPacketBuffer(PacketBuffer):
    """The library's packet buffer, taking only frames that pass :func:`sm4_frame_is_valid`.

    A candidate frame that fails (a wrong length field, a broken escape) is dropped with what came before it,
    and the search goes on; only the bytes up to a frame's stop byte are removed (the library's own trimming
    can drop the start of a frame buffered behind junk).
    """

    rejected = 0
    _buffer: bytes  # the library's (its __init__ sets it; the library ships no type information)

    def get_packet_from_buffer(self, do_update_buffer: bool = True) -> Packet | None:
        """The next valid frame's packet (None if the buffer holds none); see the class docstring.

        Parameters
        ----------
        do_update_buffer : bool
            Read what the connection has first.
        """
        if do_update_buffer:
            self.update_buffer()
        while True:
            found = Protocol.find_packet_in_buffer(self._buffer)
            if found is None:
                return None
            start, stop = found
            frame = self._buffer[start : stop + 1]
            self._buffer = self._buffer[stop + 1 :]
            if not sm4_frame_is_valid(frame):
                self.rejected += 1
                continue
            command, number, data = Protocol.extract_packet_data(frame)
            key = (command, number)
            if key in self._open_acknowledges:
                self._open_acknowledges[key] -= 1
            return self._packet_factory.create_packet_with_data(command, number, data)


class _BoundedSerialConnection(SerialPortConnection):
    """The library's serial connection, made to fail fast.

    The library's ``_read_intern`` catches a ``SerialException``, closes the port, sleeps
    ``error_timeout_in_s`` (3 s by default), reopens it and writes the last packet again; it lets an
    ``OSError`` (what a hung-up port's ``in_waiting`` raises) through as it is. Here every read, write, buffer
    clear and open raises :class:`_PortFailure` at once, nothing is retried, and writes time out after
    ``write_timeout_s``.

    Parameters
    ----------
    port : str
        Serial port path (e.g. ``/dev/ttyACM0``).
    write_timeout_s : float
        Longest a write may block [s].
    """

    def __init__(self, port: str, write_timeout_s: float) -> None:
        super().__init__(port, read_timeout_ins_s=0, write_timeout_ins_s=write_timeout_s, error_timeout_in_s=0)
        if os.name == "posix":
            self._ser.exclusive = True  # a second program on the same port fails to open it

    def _guard(self, what: str, fn: Callable[[], _T]) -> _T:
        try:
            return fn()
        except _SERIAL_ERRORS as err:
            raise _PortFailure(f"{what} failed: {type(err).__name__}: {err}") from err

    def open(self) -> None:
        """Open the port (raises :class:`_PortFailure`)."""
        self._guard("open", super().open)

    def write(self, data: bytes) -> None:
        """Write one frame (raises :class:`_PortFailure`, also on a write timeout).

        Parameters
        ----------
        data : bytes
            The frame.
        """
        if not self.is_open():
            raise _PortFailure("write failed: the port is not open")
        self._guard("write", lambda: SerialPortConnection.write(self, data))
        self.last_write_s = time.monotonic()

    def clear_buffer(self) -> None:
        """Discard unread input (raises :class:`_PortFailure`)."""
        if not self.is_open():
            raise _PortFailure("clearing the input failed: the port is not open")
        self._guard("clearing the input", self._ser.reset_input_buffer)

    def _read_intern(self) -> bytes:
        if not self.is_open():
            raise _PortFailure("read failed: the port is not open")

        def read() -> bytes:
            waiting = self._ser.in_waiting
            return self._ser.read(waiting) if waiting > 0 else b""

        return self._guard("read", read)

    def check(self) -> None:
        """Raise :class:`_PortFailure` unless the port is open and answers a status query (no I/O)."""
        if not self.is_open():
            raise _PortFailure("the port is not open")
        self._guard("status query", lambda: self._ser.in_waiting)
