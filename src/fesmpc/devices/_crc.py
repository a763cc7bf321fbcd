"""Checksums the device protocols share (the emulators keep their own, written independently).

* CRC-8 with polynomial 0x07, initial value 0, not reflected, no final XOR (CRC-8/SMBUS): ScienceMode2
  frames, and the serial encoder's lines (over their characters given odd parity);
* CRC-16/XMODEM (polynomial 0x1021, initial value 0): ScienceMode4 frames.
"""

from __future__ import annotations

__all__ = ["CRC8_TABLE", "crc8_with_table", "crc16_xmodem"]


def _crc8_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


#: CRC-8/SMBUS of each byte value (the table of polynomial 0x07).
CRC8_TABLE: tuple[int, ...] = _crc8_table()


def crc8_with_table(data: bytes, table: tuple[int, ...] = CRC8_TABLE) -> int:
    """CRC-8 (polynomial 0x07, initial value 0) of ``data``.

    Parameters
    ----------
    data : bytes
        The checked bytes.
    table : tuple of int
        The byte table (:data:`CRC8_TABLE`).
    """
    crc = 0
    for byte in data:
        crc = table[crc ^ byte]
    return crc


def crc16_xmodem(data: bytes) -> int:
    """CRC-16/XMODEM (polynomial 0x1021, initial value 0, not reflected) of ``data``.

    Parameters
    ----------
    data : bytes
        The checked bytes.
    """
    crc = 0
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
        crc &= 0xFFFF
    return crc
