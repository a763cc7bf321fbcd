"""The pages connected to the live monitor, in its server process: each page's outgoing queue and message
allowance, and what a page may send.

A page can do one thing: ask to stop (``{"type": "stop"}``). :func:`screen` drops anything else, and any message
beyond the page's rate (a token bucket of ``message_burst`` messages refilled at ``messages_per_s``), binary or
larger than ``max_message_bytes``, saying why for the session's log; the server
(:mod:`fesmpc.runtime.monitor_server`, which imports this module as a script's sibling) decides what a STOP
does. Standard library only.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Mapping
from typing import Any

__all__ = ["Page", "screen", "FLOOD_LIMIT"]

#: Messages dropped in a row for their rate after which the page is disconnected.
FLOOD_LIMIT = 100


class Page:
    """One connected page: its outgoing queue, its message allowance (a token bucket), how long it lags.

    Parameters
    ----------
    ws : websockets connection
        The page's websocket.
    peer : str
        Who it is (``host:port``, for the log).
    queue_size : int
        Messages queued for it at most (beyond them :meth:`push` drops).
    burst : int
        Messages it may send at once, before its rate applies [-].
    """

    def __init__(self, ws: Any, peer: str, queue_size: int, burst: int) -> None:
        self.ws, self.peer = ws, peer
        self.queue: asyncio.Queue[str] = asyncio.Queue(queue_size)
        self.full_since: float | None = None
        self.tokens, self.burst, self.refilled = float(burst), float(burst), time.monotonic()
        self.dropped_in_a_row = 0

    def push(self, msg: str) -> bool:
        """Queue ``msg``; False (and the lag measured) when the page has not read the earlier ones.

        Parameters
        ----------
        msg : str
            A JSON message for the page.
        """
        try:
            self.queue.put_nowait(msg)
        except asyncio.QueueFull:
            if self.full_since is None:
                self.full_since = time.monotonic()
            return False
        self.full_since = None
        return True

    def allow(self, now: float, rate: float) -> bool:
        """Whether one more message from the page is within its rate.

        Parameters
        ----------
        now : float
            ``time.monotonic()`` [s].
        rate : float
            Messages allowed per second, on average [1/s].
        """
        self.tokens = min(self.burst, self.tokens + (now - self.refilled) * rate)
        self.refilled = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


def screen(page: Page, message: str | bytes, limits: Mapping[str, Any], now: float) -> tuple[str, str] | None:
    """Why a page's message is dropped, as ``(cause, detail)`` for a ``monitor_message_dropped`` incident, or
    None for a STOP. A message beyond the page's rate counts in ``page.dropped_in_a_row`` (any other resets it).

    Parameters
    ----------
    page : Page
        The page that sent it.
    message : str or bytes
        The message.
    limits : mapping
        The monitor's configuration (``messages_per_s`` [1/s], ``max_message_bytes`` [bytes]).
    now : float
        ``time.monotonic()`` [s].
    """
    peer = page.peer
    if not page.allow(now, limits["messages_per_s"]):
        page.dropped_in_a_row += 1
        return "rate", f"page at {peer} sends more than {limits['messages_per_s']:g} messages/s: message dropped"
    page.dropped_in_a_row = 0
    if not isinstance(message, str):
        return "binary", f"binary message of {len(message)} bytes from page at {peer} dropped (a page only sends STOP)"
    size = len(message.encode("utf-8", "replace"))
    if size > limits["max_message_bytes"]:
        return (
            "size",
            f"message of {size} bytes from page at {peer} dropped (limit {limits['max_message_bytes']} bytes)",
        )
    try:
        obj = json.loads(message)
    except ValueError:
        return "json", f"malformed message (not JSON) from page at {peer} dropped: {message[:60]!r}"
    if obj != {"type": "stop"}:
        return "type", f"message {message[:60]!r} from page at {peer} dropped: a page can only stop the session"
    return None
