"""Where the live monitor listens and its limits (:class:`MonitorConfig`), and the ``[HOST:]PORT`` of the
command line (:func:`parse_address`). The session's side (:mod:`fesmpc.runtime.monitor`) sends the
configuration to the server's process as its first control line."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

from ..errors import InputError
from .monitor_http import is_loopback

__all__ = ["MonitorConfig", "parse_address"]


def parse_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` as ``(host, port)``; the host defaults to 127.0.0.1, an IPv6 host is in brackets.

    Parameters
    ----------
    text : str
        ``PORT``, ``HOST:PORT`` or ``[IPV6]:PORT`` (port 0: any free port).

    Raises
    ------
    InputError
        For anything else, naming the expected form.
    """
    t = str(text).strip()
    bad = InputError(
        f"the monitor's address must be [HOST:]PORT with PORT in 0..65535 (e.g. 8765, "
        f"127.0.0.1:8765, 0.0.0.0:8765 or [::1]:8765), got {text!r}"
    )
    if t.startswith("["):
        host, sep, rest = t[1:].partition("]")
        if not sep or not rest.startswith(":"):
            raise bad
        port = rest[1:]
    elif ":" not in t:
        host, port = "127.0.0.1", t
    elif t.count(":") == 1:
        host, port = t.split(":")
    else:
        raise bad
    if not host or not port.isdigit() or not 0 <= int(port) <= 65535 or re.search(r"[\s/?#@]", host):
        raise bad
    return host, int(port)


@dataclass(frozen=True)
class MonitorConfig:
    """Where the monitor listens and its limits.

    Attributes
    ----------
    host : str
        Address to listen on (127.0.0.1: this machine only, no token; any other address needs the token).
    port : int
        TCP port (0: any free port; :attr:`MonitorServer.port` tells which).
    history_s : float
        Seconds of samples shown, and sent to a page that connects mid-session [s].
    update_hz : float
        Updates sent to every page per second [Hz] (each carries the samples since the last one).
    stale_after_s : float
        A page that received nothing for this long shows DISCONNECTED [s] (the server sends an update,
        possibly empty, every ``1 / update_hz``).
    max_message_bytes : int
        Larger messages from a page are dropped (and logged) [bytes]; the connection stays.
    max_frame_bytes : int
        Larger messages close the connection (code 1009, logged) [bytes].
    messages_per_s : float
        Messages a page may send per second, on average [1/s]; more are dropped (and logged).
    message_burst : int
        Messages a page may send at once, before the rate applies [-].
    max_clients : int
        Pages connected at once; more are refused (503).
    feed_samples : int
        Samples the feed holds between the loop and the server's thread; when the server falls this far
        behind, the oldest are dropped (counted) [samples].
    client_backlog_s : float
        A page whose updates have been piling up unread for this long is disconnected [s].
    ping_interval_s : float
        Keep-alive ping interval [s]; a page that does not answer within the same time is disconnected.
    """

    host: str = "127.0.0.1"
    port: int = 8765
    history_s: float = 30.0
    update_hz: float = 30.0
    stale_after_s: float = 0.5
    max_message_bytes: int = 512
    max_frame_bytes: int = 65536
    messages_per_s: float = 5.0
    message_burst: int = 10
    max_clients: int = 8
    feed_samples: int = 1000
    client_backlog_s: float = 3.0
    ping_interval_s: float = 5.0

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host or re.search(r"[\s/?#@]", self.host):
            raise InputError(f"the monitor's `host` must be an address or host name, got {self.host!r}")
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise InputError(f"the monitor's `port` must be an integer in 0..65535, got {self.port!r}")
        for name, lo, hi in (
            ("history_s", 1.0, 600.0),
            ("update_hz", 1.0, 100.0),
            ("stale_after_s", 0.05, 10.0),
            ("messages_per_s", 0.1, 100.0),
            ("client_backlog_s", 0.1, 60.0),
            ("ping_interval_s", 0.1, 60.0),
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and lo <= v <= hi):
                raise InputError(f"the monitor's `{name}` must be in [{lo:g}, {hi:g}], got {v!r}")
        for name, lo in (
            ("max_message_bytes", 16),
            ("max_frame_bytes", 16),
            ("message_burst", 1),
            ("max_clients", 1),
            ("feed_samples", 16),
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise InputError(f"the monitor's `{name}` must be an integer >= {lo}, got {v!r}")
        if self.max_frame_bytes < self.max_message_bytes:
            raise InputError("the monitor's `max_frame_bytes` must be at least `max_message_bytes`")
        if 1.0 / self.update_hz >= self.stale_after_s:
            raise InputError("the monitor's `stale_after_s` must be longer than one update period (1 / update_hz)")

    @classmethod
    def from_address(cls, address: str, **limits: Any) -> MonitorConfig:
        """The configuration for ``[HOST:]PORT`` (see :func:`parse_address`).

        Parameters
        ----------
        address : str
            ``PORT``, ``HOST:PORT`` or ``[IPV6]:PORT``.
        **limits
            Any other field of :class:`MonitorConfig`.
        """
        host, port = parse_address(address)
        return cls(host=host, port=port, **limits)

    @property
    def loopback(self) -> bool:
        """Whether the server is reachable from this machine only (then no token is needed)."""
        return is_loopback(self.host)
