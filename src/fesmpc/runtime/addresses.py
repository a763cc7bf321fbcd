"""The addresses of the UDP rig protocol (``docs/rig-protocol.md``): a rig's URL ``udp://HOST:PORT`` and the
``HOST:PORT`` / ``[IPV6]:PORT`` forms of the command line and the log lines.

* :func:`parse_rig_url`: ``(host, port)`` of a rig URL (re-exported by :mod:`fesmpc.runtime.wire`);
* the helpers of both sides of the link: a ``HOST:PORT`` split (port 0 allowed where asked), a rig given in any
  of its forms, a socket address written for people.

Only the standard library is used; there is no global mutable state.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from ..errors import InputError

__all__ = ["parse_rig_url"]

_URL_FORM = "udp://HOST:PORT (e.g. udp://192.168.0.20:5005, udp://[::1]:5005)"


def _split_host_port(text: str, *, allow_port_zero: bool, form: str) -> tuple[str, int]:
    """``(host, port)`` of ``HOST:PORT`` or ``[IPV6]:PORT``; ValueError naming ``form`` otherwise."""

    def bad() -> ValueError:
        return ValueError(f"expected {form}, got {text!r}")

    if text.startswith("["):
        end = text.find("]")
        if end < 0 or not text[end + 1 :].startswith(":"):
            raise bad()
        host, port_s = text[1:end], text[end + 2 :]
    else:
        host, sep, port_s = text.rpartition(":")
        if not sep or ":" in host:
            raise bad()
    if not host or not port_s.isdigit() or not port_s.isascii():
        raise bad()
    port = int(port_s)
    if not (0 if allow_port_zero else 1) <= port <= 65535:
        raise InputError(f"port must be in [{0 if allow_port_zero else 1}, 65535], got {port} in {text!r}")
    return host, port


def parse_rig_url(url: str) -> tuple[str, int]:
    """``(host, port)`` of a rig URL ``udp://HOST:PORT``; ValueError naming the allowed form otherwise.

    Parameters
    ----------
    url : str
        The rig's address [URL ``udp://HOST:PORT``, port in [1, 65535]; an IPv6 host in brackets].
    """
    if not isinstance(url, str) or not url.startswith("udp://"):
        raise InputError(f"rig URL must be {_URL_FORM}, got {url!r}")
    return _split_host_port(url[len("udp://") :], allow_port_zero=False, form=f"rig URL {_URL_FORM}")


def _rig_address(address: str | tuple[str, int]) -> tuple[str, int]:
    """``(host, port)`` of a rig given as ``udp://HOST:PORT``, ``HOST:PORT`` or ``(host, port)``."""
    if isinstance(address, tuple):
        if len(address) != 2 or not isinstance(address[0], str) or not isinstance(address[1], int):
            raise InputError(f"rig address must be (host, port), got {address!r}")
        host, port = address
        if not 1 <= port <= 65535:
            raise InputError(f"port must be in [1, 65535], got {port}")
        return host, port
    if isinstance(address, str) and address.startswith("udp://"):
        return parse_rig_url(address)
    return _split_host_port(str(address), allow_port_zero=False, form=f"HOST:PORT or {_URL_FORM}")


def _format_addr(addr: Sequence[Any]) -> str:
    """``HOST:PORT`` of a socket address (``[HOST]:PORT`` for IPv6)."""
    host, port = addr[0], addr[1]
    return f"[{host}]:{port}" if ":" in str(host) else f"{host}:{port}"
