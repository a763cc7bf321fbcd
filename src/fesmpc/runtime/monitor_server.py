"""The live monitor's server process: the page and its websocket, apart from the session's process.

:class:`~fesmpc.runtime.monitor.MonitorServer` starts this file as a script of its own (``python
monitor_server.py --fds DATA,CONTROL,BACK``): it imports only the standard library, ``websockets`` and three
sibling modules that import nothing else either, :mod:`~fesmpc.runtime.monitor_frames` (the data pipe's
frames), :mod:`~fesmpc.runtime.monitor_http` (the page's files and the checks every request passes) and
:mod:`~fesmpc.runtime.monitor_pages` (the connected pages and what they may send), which a script finds in its
own folder, not through the package; never the session's code. It shares no interpreter lock with the 100 Hz
loop. Three pipes join them:

- **data** (the session loop writes, never waiting): one frame per sample, per event and at the session's end
  (:mod:`~fesmpc.runtime.monitor_frames`);
- **control** (the session's main thread): JSON lines ``config`` (the limits and the token, first),
  ``begin``, ``end`` and ``shutdown``; each is acknowledged on the back pipe;
- **back** (this process writes): JSON lines ``ready`` (the port), ``error``, ``ack``, ``page`` (a page
  connected), ``incident`` (for the session's log) and ``stop`` (a page pressed STOP).

The session's process gone (its pipes closed) ends this one. See :mod:`fesmpc.runtime.monitor` for what the
page may do and the security rules enforced here.
"""

from __future__ import annotations

import asyncio
import io
import json
import logging
import math
import os
import re
import signal
import sys
import time
import zipfile
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

if __package__:  # imported as fesmpc.runtime.monitor_server
    from .monitor_frames import FrameReader, sample_struct
    from .monitor_http import is_loopback, load_assets, page_headers, peer_name, refusal, refuse, response
    from .monitor_pages import FLOOD_LIMIT, Page, screen
else:  # started as a script (MonitorServer.start): its siblings from its own folder, never through the package
    sys.path.insert(0, str(Path(__file__).resolve().parent))  # (sys.path[0] already, unless PYTHONSAFEPATH)
    from monitor_frames import FrameReader, sample_struct  # type: ignore[no-redef,import-not-found]
    from monitor_http import (  # type: ignore[no-redef,import-not-found]
        is_loopback,
        load_assets,
        page_headers,
        peer_name,
        refusal,
        refuse,
        response,
    )
    from monitor_pages import FLOOD_LIMIT, Page, screen  # type: ignore[no-redef,import-not-found]

__all__ = ["MonitorProcess", "main"]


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
        self.clients: set[Page] = set()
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
    def _http(self, connection: Any, request: Any) -> Any:
        """Every request: the checks, then the page's files, the download, or None (open the websocket)."""
        denied = refusal(
            request,
            peer_name(connection),
            loopback=self.loopback,
            token=self.token,
            pages=len(self.clients),
            max_pages=self.cfg["max_clients"],
        )
        if denied is not None:
            if denied.key:
                self.incident("monitor_refused", denied.detail, key=denied.key)
            return refuse(denied.status, denied.text)
        path = urlsplit(request.path).path
        upgrade = "websocket" in request.headers.get("Upgrade", "").lower()
        if path == "/ws":
            return None
        if path == "/result.zip" and not upgrade:
            if self.zip_data is None:
                return refuse(404, "not found: the result folder is offered once the session has ended")
            return response(
                200,
                self.zip_data,
                "application/zip",
                [("Content-Disposition", f'attachment; filename="{self.zip_name}"')],
            )
        asset = self.assets.get(path)
        if asset is None or upgrade:
            return refuse(404, "not found")
        extra = page_headers(request.headers.get("Host", "")) if path == "/" else []
        return response(200, asset[0], asset[1], extra)

    async def _handler(self, ws: Any) -> None:
        """One page: hello and the history first, then its updates; its messages are checked one by one."""
        from websockets.exceptions import ConnectionClosed

        peer, c = peer_name(ws), self.cfg
        client = Page(ws, peer, max(2, int(c["client_backlog_s"] * c["update_hz"])), c["message_burst"])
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

    async def _send(self, client: Page) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            while True:
                await client.ws.send(await client.queue.get())
        except ConnectionClosed:
            pass

    def _on_message(self, client: Page, message: str | bytes) -> None:
        """A page's message: a STOP, or dropped (and logged)."""
        peer = client.peer
        drop = screen(client, message, self.cfg, time.monotonic())
        if drop is not None:
            key, detail = drop
            self.incident("monitor_message_dropped", detail, key=key)
            if key == "rate" and client.dropped_in_a_row >= FLOOD_LIMIT:
                self.incident("monitor_page_disconnected", f"page at {peer} kept flooding; disconnected")
                client.ws.transport.abort()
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
        self.assets = load_assets(self.token)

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
