"""The frames of the live monitor's data pipe, from the session's loop to the monitor's server process.

One frame per sample (``S``: the sample index, the samples dropped so far and the row's values, as doubles),
per event (``E``: JSON) and at the session's end (``C``), each behind a 3-byte head (its kind and payload
length). Frames are at most :data:`MAX_FRAME` bytes, below ``PIPE_BUF``, so that a write from the loop is whole
or not at all. The session's side packs them (:class:`fesmpc.runtime.monitor_feed.MonitorFeed`); the server's
process (:mod:`fesmpc.runtime.monitor_server`, which imports this module as a script's sibling) splits what it
reads into frames. Standard library only.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Sequence
from typing import Any

__all__ = ["sample_struct", "pack_sample", "pack_event", "pack_close", "FrameReader", "MAX_FRAME"]

#: Largest frame on the data pipe [bytes] (below PIPE_BUF, 4096 on Linux: a pipe write that size is atomic).
MAX_FRAME = 4000
_HEAD = struct.Struct("<cH")


def sample_struct(n: int) -> struct.Struct:
    """The layout of a sample frame's payload for rows of ``n`` values: index, drops so far, the values.

    Parameters
    ----------
    n : int
        Values per row (the columns after ``k``).
    """
    return struct.Struct(f"<qq{n}d")


def pack_sample(fmt: struct.Struct, k: int, dropped: int, values: Sequence[float]) -> bytes:
    """One sample as a data frame.

    Parameters
    ----------
    fmt : struct.Struct
        ``struct.Struct(f"<qq{n}d")`` for rows of ``n`` values.
    k : int
        Sample index [-].
    dropped : int
        Samples the session could not hand over so far (the pipe was full) [-].
    values : sequence of float
        The row's values, in the columns' order (SI units; NaN where unknown).
    """
    payload = fmt.pack(k, dropped, *values)
    return _HEAD.pack(b"S", len(payload)) + payload


def pack_event(event: dict[str, Any]) -> bytes:
    """One event (``k``, ``t``, ``kind``, ``detail``) as a data frame, its detail shortened to fit.

    Parameters
    ----------
    event : dict
        The event (``t`` in s; a missing or non-finite time is sent as null).
    """
    e: dict[str, Any] = {
        "k": int(event.get("k", -1)),
        "t": _finite(event.get("t")),
        "kind": str(event.get("kind", "?"))[:60],
        "detail": str(event.get("detail", ""))[:1000],
    }
    payload = json.dumps(e).encode()
    while len(payload) > MAX_FRAME - _HEAD.size:  # non-ASCII details escape to 6 bytes a character
        e["detail"] = e["detail"][: len(e["detail"]) // 2]
        payload = json.dumps(e).encode()
    return _HEAD.pack(b"E", len(payload)) + payload


def pack_close() -> bytes:
    """The frame saying that the session ended."""
    return _HEAD.pack(b"C", 0)


class FrameReader:
    """Splits the bytes read from the data pipe into frames ``(kind, payload)``."""

    def __init__(self) -> None:
        self.buf = bytearray()

    def feed(self, chunk: bytes) -> list[tuple[bytes, bytes]]:
        """The complete frames so far (a partial one waits for the next chunk).

        Parameters
        ----------
        chunk : bytes
            Bytes read from the pipe.
        """
        self.buf += chunk
        out, pos, n = [], 0, len(self.buf)
        while n - pos >= _HEAD.size:
            kind, size = _HEAD.unpack_from(self.buf, pos)
            if n - pos - _HEAD.size < size:
                break
            out.append((kind, bytes(self.buf[pos + _HEAD.size : pos + _HEAD.size + size])))
            pos += _HEAD.size + size
        del self.buf[:pos]
        return out


def _finite(v: Any) -> float | None:
    """``v`` as a finite float, else None (JSON has no NaN)."""
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None
