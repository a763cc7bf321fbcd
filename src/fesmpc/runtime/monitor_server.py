"""The live monitor's server process: the page and its websocket, apart from the session's process.

:class:`~fesmpc.runtime.monitor.MonitorServer` starts this file as a script of its own (``python
monitor_server.py --fds DATA,CONTROL,BACK``): it imports only the standard library and ``websockets``,
never the session's code, and shares no interpreter lock with the 100 Hz loop. Three pipes join them:

- **data** (the session loop writes, never waiting): one frame per sample (``S``: the sample index and the
  row's values, as doubles), per event (``E``: JSON) and at the session's end (``C``);
- **control** (the session's main thread): JSON lines ``config`` (the limits and the token, first),
  ``begin``, ``end`` and ``shutdown``; each is acknowledged on the back pipe;
- **back** (this process writes): JSON lines ``ready`` (the port), ``error``, ``ack``, ``incident`` (for the
  session's log) and ``stop`` (a page pressed STOP).

Frames on the data pipe are at most :data:`MAX_FRAME` bytes, below ``PIPE_BUF``, so that a write from the
loop is whole or not at all. The session's process gone (its pipes closed) ends this one. See
:mod:`fesmpc.runtime.monitor` for what the page may do and the security rules enforced here.
"""

from __future__ import annotations

import asyncio
import hmac
import http
import io
import ipaddress
import json
import logging
import math
import os
import re
import signal
import struct
import sys
import time
import zipfile
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

__all__ = [
    "MonitorProcess",
    "sample_struct",
    "pack_sample",
    "pack_event",
    "pack_close",
    "FrameReader",
    "is_loopback",
    "MAX_FRAME",
    "STOP_REASON",
    "main",
]

#: The reason a STOP from a page gives the session (its ``stop_reason``: ``emergency stop: ...``).
STOP_REASON = "stopped from the monitor"
#: Largest frame on the data pipe [bytes] (below PIPE_BUF, 4096 on Linux: a pipe write that size is atomic).
MAX_FRAME = 4000
_HEAD = struct.Struct("<cH")
_PAGE_DIR = Path(__file__).resolve().with_name("monitor_page")
_PAGE = {  # URL path -> (file in monitor_page/, content type); nothing else is served
    "/": ("index.html", "text/html; charset=utf-8"),
    "/monitor.js": ("monitor.js", "text/javascript; charset=utf-8"),
    "/monitor.css": ("monitor.css", "text/css; charset=utf-8"),
    "/vendor/uPlot.iife.min.js": ("vendor/uPlot.iife.min.js", "text/javascript; charset=utf-8"),
    "/vendor/uPlot.min.css": ("vendor/uPlot.min.css", "text/css; charset=utf-8"),
    "/vendor/LICENSE": ("vendor/LICENSE", "text/plain; charset=utf-8"),
}


# ---------------------------------------------------------------------------------------- data frames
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
        The event.
    """
    e = {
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
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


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


def _peer(connection: Any) -> str:
    addr = getattr(connection, "remote_address", None)
    if isinstance(addr, tuple) and len(addr) >= 2:
        return f"[{addr[0]}]:{addr[1]}" if ":" in str(addr[0]) else f"{addr[0]}:{addr[1]}"
    return "?"


class _Client:
    """One connected page: its outgoing queue, its message allowance (a token bucket), how long it lags."""

    def __init__(self, ws: Any, peer: str, queue_size: int, burst: int) -> None:
        self.ws, self.peer = ws, peer
        self.queue: asyncio.Queue[str] = asyncio.Queue(queue_size)
        self.full_since: float | None = None
        self.tokens, self.burst, self.refilled = float(burst), float(burst), time.monotonic()
        self.dropped_in_a_row = 0

    def push(self, msg: str) -> bool:
        """Queue ``msg``; False (and the lag measured) when the page has not read the earlier ones."""
        try:
            self.queue.put_nowait(msg)
        except asyncio.QueueFull:
            if self.full_since is None:
                self.full_since = time.monotonic()
            return False
        self.full_since = None
        return True

    def allow(self, now: float, rate: float) -> bool:
        """Whether one more message from the page is within its rate."""
        self.tokens = min(self.burst, self.tokens + (now - self.refilled) * rate)
        self.refilled = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class _IncidentLog(logging.Handler):
    """Turns the websockets library's warnings and errors into incidents."""

    def __init__(self, server: MonitorProcess) -> None:
        super().__init__(logging.WARNING)
        self.server = server

    def emit(self, record: logging.LogRecord) -> None:
        self.server.incident("monitor_error", f"websocket server: {record.getMessage()[:200]}")


class MonitorProcess:
    """The server of the monitor's process: serves the page, streams the session, forwards STOP.

    Parameters
    ----------
    data_fd, control_fd, back_fd : int
        The pipes' file descriptors (see the module's documentation).
    """

    def __init__(self, data_fd: int, control_fd: int, back_fd: int) -> None:
        self.data_fd, self.control_fd = data_fd, control_fd
        self.back = os.fdopen(back_fd, "w", buffering=1)
        self.cfg: dict[str, Any] = {}
        self.token: str | None = None
        self.loopback = True
        self.frames = FrameReader()
        self.control_buf = bytearray()
        self.columns: list[str] = ["k"]
        self.sample_fmt = sample_struct(0)
        self.dropped = 0
        self.rows: list[list[Any]] = []
        self.events: list[dict[str, Any]] = []
        self.mode, self.state, self.speed = "live", "waiting", 1.0
        self.meta: dict[str, str] = {}
        self.history: deque[tuple[float, str]] = deque()
        self.event_history: deque[dict[str, Any]] = deque(maxlen=200)
        self.missed = 0
        self.stop_sent = False
        self.clients: set[_Client] = set()
        self.end_msg: str | None = None
        self.zip_data: bytes | None = None
        self.zip_name = "fesmpc-result.zip"
        self.throttle: dict[tuple[str, str], tuple[float, int, str]] = {}
        self.assets: dict[str, tuple[bytes, str]] = {}
        self.closing: asyncio.Event | None = None
        self.logger = logging.getLogger("fesmpc.monitor_server")
        self.logger.propagate = False
        self.logger.addHandler(_IncidentLog(self))

    # ------------------------------------------------------------------ to the session
    def send_back(self, msg: dict[str, Any]) -> None:
        """One JSON line to the session's process."""
        try:
            self.back.write(json.dumps(msg) + "\n")
        except (BrokenPipeError, ValueError, OSError):  # the session's process is gone: we end too
            if self.closing is not None:
                self.closing.set()

    def incident(self, kind: str, detail: str, *, key: str = "", throttle: bool = True) -> None:
        """An incident for the session's log: at most one per kind and cause a second (the rest counted).

        Parameters
        ----------
        kind : str
            Event kind (``monitor_...``).
        detail : str
            What happened.
        key : str
            The cause within the kind (e.g. ``"size"``, ``"json"``): each cause is held back on its own.
        throttle : bool
            False: never held back (STOP).
        """
        now = time.monotonic()
        if throttle:
            last, suppressed, _ = self.throttle.get((kind, key), (-math.inf, 0, ""))
            if now - last < 1.0:
                self.throttle[(kind, key)] = (last, suppressed + 1, detail)
                return
            self.throttle[(kind, key)] = (now, 0, detail)
        self.send_back({"type": "incident", "kind": kind, "detail": detail})

    def _flush_throttled(self, now: float) -> None:
        """Count the incidents held back, once their second has passed (with the last one's detail)."""
        for (kind, key), (last, suppressed, detail) in list(self.throttle.items()):
            if suppressed and now - last >= 1.0:
                self.throttle[(kind, key)] = (now, 0, detail)
                self.send_back(
                    {
                        "type": "incident",
                        "kind": kind,
                        "detail": f"{suppressed} more in the last second, the last: {detail}",
                    }
                )

    # ------------------------------------------------------------------ the pipes
    def _read_data(self) -> None:
        """Everything on the data pipe now (samples, events, the session's end)."""
        while True:
            try:
                chunk = os.read(self.data_fd, 1 << 16)
            except BlockingIOError:
                return
            if not chunk:  # the session's process closed the pipe: it is gone
                asyncio.get_running_loop().remove_reader(self.data_fd)
                return
            for kind, payload in self.frames.feed(chunk):
                if kind == b"S":
                    if len(payload) == self.sample_fmt.size:
                        row = self.sample_fmt.unpack(payload)
                        self.dropped = row[1]
                        self.rows.append([row[0], *(v if math.isfinite(v) else None for v in row[2:])])
                elif kind == b"E":
                    self.events.append(json.loads(payload))
                elif kind == b"C" and self.state in ("live", "replay"):
                    self.state = "ended"

    def _read_control(self) -> None:
        try:
            chunk = os.read(self.control_fd, 1 << 16)
        except BlockingIOError:
            return
        if not chunk:  # the session's process is gone
            assert self.closing is not None
            self.closing.set()
            return
        self.control_buf += chunk
        self._control_lines()

    def _control_lines(self) -> None:
        while b"\n" in self.control_buf:
            line, _, rest = bytes(self.control_buf).partition(b"\n")
            self.control_buf = bytearray(rest)
            msg = json.loads(line)
            kind = msg.get("type")
            if kind == "begin":
                self._begin(msg)
            elif kind == "end":
                self._end(msg)
            elif kind == "shutdown":
                assert self.closing is not None
                self.closing.set()
            self.send_back({"type": "ack", "what": kind})

    def _begin(self, msg: dict[str, Any]) -> None:
        self._read_data()
        self._tick()  # what is left of the last session goes out first
        self.columns = list(msg["columns"])
        self.sample_fmt = sample_struct(len(self.columns) - 1)
        self.dropped = 0
        self.mode = self.state = msg["mode"]
        self.speed = float(msg.get("speed", 1.0))
        self.meta = {str(k): str(v)[:80] for k, v in msg.get("meta", {}).items()}
        self.history.clear()
        self.event_history.clear()
        self.rows, self.events = [], []
        self.missed = 0
        self.end_msg, self.zip_data = None, None
        self.stop_sent = bool(msg.get("stop_requested"))
        self._broadcast(self._hello())
        self._broadcast(self._history_message())

    def _end(self, msg: dict[str, Any]) -> None:
        self._read_data()  # every sample the session wrote before it ended
        self._tick()
        self.state = "ended"
        name = re.sub(r"[^A-Za-z0-9_.-]+", "_", str(msg.get("name", "fesmpc-result")))[:120]
        folder = Path(msg["folder"]) if msg.get("folder") else None
        files = [Path(f) for f in msg.get("files", [])]
        self.zip_data = _zip(name, folder, files) if folder is not None or files else None
        self.zip_name = name + ".zip"
        q = f"?token={self.token}" if self.token else ""
        self.end_msg = json.dumps(
            {
                "type": "end",
                "reason": str(msg.get("reason", "")),
                "download": f"result.zip{q}" if self.zip_data is not None else None,
                "filename": self.zip_name,
            }
        )
        self._broadcast(self.end_msg)

    # ------------------------------------------------------------------ the pages
    def _tick(self) -> None:
        """Send every page one update with the new rows and events (also when there are none: a heartbeat)."""
        now = time.monotonic()
        rows, events = self.rows, self.events
        self.rows, self.events = [], []
        self._flush_throttled(now)
        frag = ""
        if rows:
            frag = json.dumps(rows, allow_nan=False)[1:-1]
            t_last = rows[-1][1] if rows[-1][1] is not None else 0.0
            self.history.append((t_last, frag))
            while self.history and self.history[0][0] < t_last - self.cfg["history_s"] - 1.0:
                self.history.popleft()
        for e in events:
            self.missed += e.get("kind") == "deadline_missed"
            self.event_history.append(e)
        stats = {"missed": self.missed, "pages": len(self.clients), "dropped": self.dropped}
        msg = (
            '{"type":"update","state":'
            + json.dumps(self.state)
            + ',"rows":['
            + frag
            + '],"events":'
            + json.dumps(events, allow_nan=False)
            + ',"stats":'
            + json.dumps(stats)
            + "}"
        )
        backlog = self.cfg["client_backlog_s"]
        for client in list(self.clients):
            if not client.push(msg) and client.full_since is not None and now - client.full_since > backlog:
                self.incident(
                    "monitor_page_disconnected", f"page at {client.peer} read nothing for {backlog:g} s; disconnected"
                )
                self.clients.discard(client)
                client.ws.transport.abort()

    def _hello(self) -> str:
        c = self.cfg
        return json.dumps(
            {
                "type": "hello",
                "mode": self.mode,
                "state": self.state,
                "speed": self.speed,
                "columns": self.columns,
                "meta": self.meta,
                "history_s": c["history_s"],
                "update_hz": c["update_hz"],
                "stale_after_s": c["stale_after_s"],
                "stop_requested": self.stop_sent,
            }
        )

    def _history_message(self) -> str:
        return (
            '{"type":"history","rows":['
            + ",".join(f for _, f in self.history if f)
            + '],"events":'
            + json.dumps(list(self.event_history), allow_nan=False)
            + "}"
        )

    def _broadcast(self, msg: str) -> None:
        for client in list(self.clients):
            client.push(msg)

    # ------------------------------------------------------------------ HTTP and the websocket
    def _response(self, status: int, body: bytes, ctype: str, extra: Sequence[tuple[str, str]] = ()) -> Any:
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

    def _refuse(self, status: int, text: str) -> Any:
        return self._response(status, (text + "\n").encode(), "text/plain; charset=utf-8")

    def _http(self, connection: Any, request: Any) -> Any:
        """Every request: the checks, then the page's files, the download, or None (open the websocket)."""
        peer = _peer(connection)
        url = urlsplit(request.path)
        host = request.headers.get("Host", "")
        upgrade = "websocket" in request.headers.get("Upgrade", "").lower()
        what = "websocket" if upgrade else f"request for {url.path[:60]!r}"
        if self.loopback and not is_loopback(urlsplit("//" + host).hostname or ""):
            self.incident(
                "monitor_refused",
                f"{what} from {peer} for host {host[:80]!r} refused (the monitor answers to loopback names only)",
                key="host",
            )
            return self._refuse(403, "forbidden: this monitor answers to 127.0.0.1 and localhost only")
        if self.token is not None:
            given = parse_qs(url.query).get("token", [""])[0]
            if not hmac.compare_digest(given.encode(), self.token.encode()):
                self.incident("monitor_refused", f"{what} from {peer} without a valid token refused", key="token")
                return self._refuse(
                    403, "forbidden: open the address printed when the monitor started (it has the token)"
                )
        if url.path == "/ws":
            if not upgrade:
                return self._refuse(400, "bad request: /ws is the websocket")
            origin = request.headers.get("Origin")
            if origin is not None and urlsplit(origin).netloc != host:
                self.incident(
                    "monitor_refused",
                    f"websocket from {peer} with origin {origin[:80]!r} refused (another site's page)",
                    key="origin",
                )
                return self._refuse(403, "forbidden: another site's page")
            if len(self.clients) >= self.cfg["max_clients"]:
                self.incident(
                    "monitor_refused",
                    f"websocket from {peer} refused: {self.cfg['max_clients']} pages are connected already",
                    key="clients",
                )
                return self._refuse(503, "too many pages connected")
            return None
        if url.path == "/result.zip" and not upgrade:
            if self.zip_data is None:
                return self._refuse(404, "not found: the result folder is offered once the session has ended")
            return self._response(
                200,
                self.zip_data,
                "application/zip",
                [("Content-Disposition", f'attachment; filename="{self.zip_name}"')],
            )
        asset = self.assets.get(url.path)
        if asset is None or upgrade:
            return self._refuse(404, "not found")
        extra = []
        if url.path == "/":
            ws_self = f" ws://{host}" if re.fullmatch(r"[A-Za-z0-9.:\[\]-]{1,300}", host) else ""
            extra = [
                (
                    "Content-Security-Policy",
                    "default-src 'none'; script-src 'self'; style-src 'self'; "
                    f"img-src 'self' data:; connect-src 'self'{ws_self}; frame-ancestors 'none'; "
                    "base-uri 'none'; form-action 'none'",
                )
            ]
        return self._response(200, asset[0], asset[1], extra)

    async def _handler(self, ws: Any) -> None:
        """One page: hello and the history first, then its updates; its messages are checked one by one."""
        from websockets.exceptions import ConnectionClosed

        peer, c = _peer(ws), self.cfg
        client = _Client(ws, peer, max(2, int(c["client_backlog_s"] * c["update_hz"])), c["message_burst"])
        client.push(self._hello())
        client.push(self._history_message())
        if self.end_msg is not None:
            client.push(self.end_msg)
        self.clients.add(client)
        self.send_back({"type": "page"})
        self.incident("monitor_page_connected", f"page connected from {peer}")
        sender = asyncio.create_task(self._send(client))
        try:
            async for message in ws:
                self._on_message(client, message)
        except ConnectionClosed:
            pass
        finally:
            self.clients.discard(client)
            sender.cancel()
            code = ws.close_code
            sent = getattr(ws.protocol, "close_sent", None)  # what this side closed with: 1009, message too big
            if sent is not None and sent.code == 1009:
                self.incident(
                    "monitor_message_dropped",
                    f"message from page at {peer} larger than {c['max_frame_bytes']} bytes: dropped, connection closed",
                    key="frame",
                )
            self.incident("monitor_page_disconnected", f"page at {peer} disconnected (code {code})")

    async def _send(self, client: _Client) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            while True:
                await client.ws.send(await client.queue.get())
        except ConnectionClosed:
            pass

    def _on_message(self, client: _Client, message: str | bytes) -> None:
        """A page's message: a STOP, or dropped (and logged)."""
        c, peer = self.cfg, client.peer
        if not client.allow(time.monotonic(), c["messages_per_s"]):
            client.dropped_in_a_row += 1
            self.incident(
                "monitor_message_dropped",
                f"page at {peer} sends more than {c['messages_per_s']:g} messages/s: message dropped",
                key="rate",
            )
            if client.dropped_in_a_row >= 100:
                self.incident("monitor_page_disconnected", f"page at {peer} kept flooding; disconnected")
                client.ws.transport.abort()
            return
        client.dropped_in_a_row = 0
        if not isinstance(message, str):
            self.incident(
                "monitor_message_dropped",
                f"binary message of {len(message)} bytes from page at {peer} dropped (a page only sends STOP)",
                key="binary",
            )
            return
        size = len(message.encode("utf-8", "replace"))
        if size > c["max_message_bytes"]:
            self.incident(
                "monitor_message_dropped",
                f"message of {size} bytes from page at {peer} dropped (limit {c['max_message_bytes']} bytes)",
                key="size",
            )
            return
        try:
            obj = json.loads(message)
        except ValueError:
            self.incident(
                "monitor_message_dropped",
                f"malformed message (not JSON) from page at {peer} dropped: {message[:60]!r}",
                key="json",
            )
            return
        if obj != {"type": "stop"}:
            self.incident(
                "monitor_message_dropped",
                f"message {message[:60]!r} from page at {peer} dropped: a page can only stop the session",
                key="type",
            )
            return
        if self.mode == "replay" or self.state == "ended":
            self.incident(
                "monitor_message_dropped", f"STOP from page at {peer} dropped: no session is running", key="idle"
            )
            client.push('{"type":"stop_ack","accepted":false}')
            return
        if not self.stop_sent:
            self.stop_sent = True
            # the incident first: the session logs it before the emergency stop it causes
            self.incident("monitor_stop", f"STOP pressed on the page at {peer}", throttle=False)
            self.send_back({"type": "stop"})
        self._broadcast('{"type":"stop_ack","accepted":true}')

    # ------------------------------------------------------------------ running
    def _load_assets(self) -> None:
        q = f"?token={self.token}" if self.token else ""
        for path, (name, ctype) in _PAGE.items():
            body = (_PAGE_DIR / name).read_bytes()
            if name == "index.html":
                body = body.replace(b"__QUERY__", q.encode())
            self.assets[path] = (body, ctype)

    def _configure(self) -> None:
        """The first control line: the limits and the token (never on the command line, which others see)."""
        buf = b""
        while b"\n" not in buf:
            chunk = os.read(self.control_fd, 1 << 16)
            if not chunk:
                raise SystemExit(0)
            buf += chunk
        line, _, rest = buf.partition(b"\n")
        self.control_buf = bytearray(rest)
        msg = json.loads(line)
        self.cfg, self.token = msg["config"], msg.get("token")
        self.loopback = is_loopback(self.cfg["host"])
        self._load_assets()

    async def run(self) -> None:
        """Listen, tell the session the port, serve until told to stop (or the session's process is gone)."""
        from websockets.asyncio.server import serve

        self._configure()
        loop = asyncio.get_running_loop()
        self.closing = asyncio.Event()
        c = self.cfg
        host = "127.0.0.1" if c["host"].lower() == "localhost" else c["host"]
        try:
            server = await serve(
                self._handler,
                host,
                c["port"],
                process_request=self._http,
                compression=None,
                max_size=c["max_frame_bytes"],
                max_queue=4,
                write_limit=1 << 16,
                ping_interval=c["ping_interval_s"],
                ping_timeout=c["ping_interval_s"],
                close_timeout=1.0,
                open_timeout=5.0,
                server_header=None,
                logger=self.logger,
            )
        except OSError as err:
            self.send_back({"type": "error", "message": err.strerror or str(err)})
            return
        os.set_blocking(self.data_fd, False)
        os.set_blocking(self.control_fd, False)
        loop.add_reader(self.data_fd, self._read_data)
        loop.add_reader(self.control_fd, self._read_control)
        self.send_back({"type": "ready", "port": int(next(iter(server.sockets)).getsockname()[1])})
        self._control_lines()  # any that came with the configuration
        pump = asyncio.create_task(self._pump())
        try:
            await self.closing.wait()
        finally:
            pump.cancel()
            server.close()
            try:
                await asyncio.wait_for(server.wait_closed(), 3.0)
            except TimeoutError:  # a page that does not answer the close: its connection is dropped
                for client in list(self.clients):
                    client.ws.transport.abort()

    async def _pump(self) -> None:
        period = 1.0 / self.cfg["update_hz"]
        while True:
            await asyncio.sleep(period)
            self._tick()


def _zip(name: str, folder: Path | None, files: Sequence[Path]) -> bytes:
    """``folder``'s files and ``files`` in one zip, under a folder ``name``."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        if folder is not None and folder.is_dir():
            for p in sorted(folder.rglob("*")):
                if p.is_file():
                    z.write(p, f"{name}/{p.relative_to(folder).as_posix()}")
        for f in files:
            if f.is_file():
                z.write(f, f"{name}/{f.name}")
    return buf.getvalue()


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the monitor's process: ``monitor_server.py --fds DATA,CONTROL,BACK``.

    Parameters
    ----------
    argv : sequence of str, optional
        The arguments (default: ``sys.argv[1:]``).
    """
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 2 or args[0] != "--fds":
        print("usage: monitor_server.py --fds DATA,CONTROL,BACK (started by fesmpc's MonitorServer)", file=sys.stderr)
        return 2
    data_fd, control_fd, back_fd = (int(x) for x in args[1].split(","))
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the session's to handle; it shuts this down
    try:
        os.nice(5)  # the session's loop comes first when the cores are busy
    except OSError:
        pass
    asyncio.run(MonitorProcess(data_fd, control_fd, back_fd).run())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
