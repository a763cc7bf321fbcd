"""The live monitor's HTTP side, in its server process: the page's files, the checks every request passes and
the responses with their security headers.

The server (:mod:`fesmpc.runtime.monitor_server`, which imports this module as a script's sibling) serves only
the files of ``monitor_page/`` named in :data:`PAGE`, and before anything else checks each request
(:func:`refusal`): on a loopback address only loopback ``Host`` names (no DNS rebinding), elsewhere the token in
the query; for the websocket also no other site's page (``Origin``) and at most so many pages. The page itself
comes with a Content-Security-Policy that lets it load nothing but its own files and talk only to its own
websocket (:func:`page_headers`). Standard library only, and ``websockets`` (imported where a response is
built, so that the session's side can use :func:`is_loopback` without it).
"""

from __future__ import annotations

import hmac
import http
import ipaddress
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple
from urllib.parse import parse_qs, urlsplit

__all__ = [
    "PAGE",
    "Refusal",
    "is_loopback",
    "peer_name",
    "load_assets",
    "refusal",
    "response",
    "refuse",
    "page_headers",
]

_PAGE_DIR = Path(__file__).resolve().with_name("monitor_page")
#: URL path -> (file in ``monitor_page/``, content type); nothing else is served.
PAGE = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/monitor.js": ("monitor.js", "text/javascript; charset=utf-8"),
    "/monitor.css": ("monitor.css", "text/css; charset=utf-8"),
    "/vendor/uPlot.iife.min.js": ("vendor/uPlot.iife.min.js", "text/javascript; charset=utf-8"),
    "/vendor/uPlot.min.css": ("vendor/uPlot.min.css", "text/css; charset=utf-8"),
    "/vendor/LICENSE": ("vendor/LICENSE", "text/plain; charset=utf-8"),
}


class Refusal(NamedTuple):
    """A request refused: its HTTP status and text, and the incident for the session's log (``key`` is its
    cause within ``monitor_refused``; empty: not logged)."""

    status: int
    text: str
    key: str = ""
    detail: str = ""


def is_loopback(host: str) -> bool:
    """Whether ``host`` (an address, or ``localhost``) is on the loopback.

    Parameters
    ----------
    host : str
        Address or host name (brackets of an IPv6 address removed).
    """
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def peer_name(connection: Any) -> str:
    """``host:port`` (``[host]:port`` for IPv6) of a connection's other end, ``?`` where unknown.

    Parameters
    ----------
    connection : websockets connection
        The connection (its ``remote_address``).
    """
    addr = getattr(connection, "remote_address", None)
    if isinstance(addr, tuple) and len(addr) >= 2:
        return f"[{addr[0]}]:{addr[1]}" if ":" in str(addr[0]) else f"{addr[0]}:{addr[1]}"
    return "?"


def load_assets(token: str | None) -> dict[str, tuple[bytes, str]]:
    """The page's files by URL path, as ``(body, content type)``; the page's links carry the token.

    Parameters
    ----------
    token : str, optional
        The token every request must carry (None: on the loopback, none needed).
    """
    q = f"?token={token}" if token else ""
    assets = {}
    for path, (name, ctype) in PAGE.items():
        body = (_PAGE_DIR / name).read_bytes()
        if name == "index.html":
            body = body.replace(b"__QUERY__", q.encode())
        assets[path] = (body, ctype)
    return assets


def refusal(
    request: Any, peer: str, *, loopback: bool, token: str | None, pages: int, max_pages: int
) -> Refusal | None:
    """Why a request is refused, or None to go on (its file, the download, or the websocket at ``/ws``).

    Parameters
    ----------
    request : websockets.http11.Request
        The request (its path with the query, its headers).
    peer : str
        Who sent it (for the log).
    loopback : bool
        The server listens on a loopback address: only loopback ``Host`` names are answered.
    token : str, optional
        The token every request must carry in its query (None: none needed).
    pages : int
        Pages connected now.
    max_pages : int
        Pages allowed at once; a websocket beyond them is refused (503).
    """
    url = urlsplit(request.path)
    host = request.headers.get("Host", "")
    upgrade = "websocket" in request.headers.get("Upgrade", "").lower()
    what = "websocket" if upgrade else f"request for {url.path[:60]!r}"
    if loopback and not is_loopback(urlsplit("//" + host).hostname or ""):
        return Refusal(
            403,
            "forbidden: this monitor answers to 127.0.0.1 and localhost only",
            "host",
            f"{what} from {peer} for host {host[:80]!r} refused (the monitor answers to loopback names only)",
        )
    if token is not None:
        given = parse_qs(url.query).get("token", [""])[0]
        if not hmac.compare_digest(given.encode(), token.encode()):
            return Refusal(
                403,
                "forbidden: open the address printed when the monitor started (it has the token)",
                "token",
                f"{what} from {peer} without a valid token refused",
            )
    if url.path != "/ws":
        return None
    if not upgrade:
        return Refusal(400, "bad request: /ws is the websocket")
    origin = request.headers.get("Origin")
    if origin is not None and urlsplit(origin).netloc != host:
        return Refusal(
            403,
            "forbidden: another site's page",
            "origin",
            f"websocket from {peer} with origin {origin[:80]!r} refused (another site's page)",
        )
    if pages >= max_pages:
        return Refusal(
            503,
            "too many pages connected",
            "clients",
            f"websocket from {peer} refused: {max_pages} pages are connected already",
        )
    return None


def response(status: int, body: bytes, ctype: str, extra: Sequence[tuple[str, str]] = ()) -> Any:
    """An HTTP response that closes the connection, is never cached, is not sniffed and sends no referrer.

    Parameters
    ----------
    status : int
        HTTP status code.
    body : bytes
        The body.
    ctype : str
        Its content type.
    extra : sequence of (str, str)
        More headers.
    """
    from websockets.datastructures import Headers
    from websockets.http11 import Response

    headers = Headers(
        [
            ("Connection", "close"),
            ("Content-Length", str(len(body))),
            ("Content-Type", ctype),
            ("Cache-Control", "no-store"),
            ("X-Content-Type-Options", "nosniff"),
            ("Referrer-Policy", "no-referrer"),
            *extra,
        ]
    )
    return Response(status, http.HTTPStatus(status).phrase, headers, body)


def refuse(status: int, text: str) -> Any:
    """A plain-text response saying why (a refusal, a file not found).

    Parameters
    ----------
    status : int
        HTTP status code.
    text : str
        What the browser shows.
    """
    return response(status, (text + "\n").encode(), "text/plain; charset=utf-8")


def page_headers(host: str) -> list[tuple[str, str]]:
    """The page's Content-Security-Policy: its own scripts, styles and images only, no frames, no forms, and
    connections only to itself (its websocket on ``host``, named where it is a plain host name).

    Parameters
    ----------
    host : str
        The request's ``Host``.
    """
    ws_self = f" ws://{host}" if re.fullmatch(r"[A-Za-z0-9.:\[\]-]{1,300}", host) else ""
    return [
        (
            "Content-Security-Policy",
            "default-src 'none'; script-src 'self'; style-src 'self'; "
            f"img-src 'self' data:; connect-src 'self'{ws_self}; frame-ancestors 'none'; "
            "base-uri 'none'; form-action 'none'",
        )
    ]
