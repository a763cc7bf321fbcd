"""The live monitor: a page in the browser that watches a session and can stop it.

:class:`MonitorServer` starts the monitor's server in a process of its own
(:mod:`fesmpc.runtime.monitor_server`: the static page with the vendored uPlot, so that the page loads
nothing from the internet, and one websocket), so that nothing it does (a slow page, a flood of messages, a
page connecting and receiving 30 s of history) takes the interpreter lock from the 100 Hz loop. The loop
hands every sample and event to the session's :class:`MonitorFeed`, a :class:`~fesmpc.runtime.taps.Tap`
that writes one small frame per sample to a non-blocking pipe (a write of at most 4000 bytes: whole or not
at all): when the server's process falls behind and the pipe is full, the sample is dropped and counted,
and the loop goes on. The server sends every page ``update_hz`` updates a second; a page that stops
reading has its updates dropped and is disconnected after ``client_backlog_s``.

The page can do one thing: ask to stop. The feed is also a :class:`~fesmpc.runtime.loop.StopSource`: the
loop asks it before every sample and again when the sample's deadline has come, so that a STOP that reached
the session's process ends the session (stimulation zero, ``"stopped from the monitor"`` in the log) within
one control period. Any other message is dropped and logged; nothing a page sends can start a session,
change a reference or raise a current. If the server's process dies during a session, the session stops
too (its STOP button would no longer work), with that reason in the log.

Security (enforced by the server): it listens on 127.0.0.1 unless told otherwise, and then answers only
requests whose ``Host`` is a loopback name (no DNS rebinding). On any other address a random token
(:func:`secrets.token_urlsafe`) is printed with the URL at start, and every request without it (the page,
its files, the websocket, the download) is refused. A websocket from another site's page (its ``Origin``)
is refused; messages are limited in size (``max_message_bytes``: dropped; ``max_frame_bytes``: the
connection is closed) and rate (``messages_per_s``), and at most ``max_clients`` pages are connected. Every
refusal and dropped message is an event in the session's log (at most one per kind and cause a second, with a
count of the rest).

This module is the session's side and its public face: :class:`MonitorServer` here, :class:`MonitorConfig`
and :func:`parse_address` from :mod:`fesmpc.runtime.monitor_config`, :class:`MonitorFeed` and
:data:`STOP_REASON` from :mod:`fesmpc.runtime.monitor_feed` (imported from here as before).
"""

from __future__ import annotations

import fcntl
import json
import os
import queue
import re
import secrets
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ..errors import FesmpcError, InputError
from ..extras import require
from ..results.series import FIELDS
from . import monitor_server
from .monitor_config import MonitorConfig, parse_address
from .monitor_feed import STOP_REASON, MonitorFeed

__all__ = ["MonitorConfig", "MonitorFeed", "MonitorServer", "parse_address", "STOP_REASON", "SERVER_GONE", "COLUMNS"]

#: The reason a session stops when the monitor's server process dies under it.
SERVER_GONE = "the monitor's server process ended unexpectedly (its STOP button no longer works)"
#: The columns of the rows sent to the page: the sample index, then every TimeSeries field (SI units).
COLUMNS: tuple[str, ...] = ("k", *FIELDS)


def _page_meta(metadata: Mapping[str, Any]) -> dict[str, str]:
    """What the page's header shows of the session's metadata (short strings only)."""
    out = {}
    for key in ("participant", "protocol", "controller", "plant", "rig"):
        v = metadata.get(key)
        if isinstance(v, Mapping):
            v = v.get("name", v.get("kind"))
        if v is not None:
            out[key] = str(v)[:80]
    if metadata.get("actuators"):  # the machine's inputs: the page shows the knee motor's panel where it has one
        out["actuators"] = ", ".join(map(str, metadata["actuators"]))[:80]
    return out


class MonitorServer:
    """The live monitor of one session at a time (see the module's documentation).

    Use: :meth:`start` (prints nothing: :attr:`url` is the address to give); ``feed = begin(metadata)``
    and give ``feed`` to the session as a tap and a stop source; after the session :meth:`end` (the page
    then says why it ended and offers the result folder as a zip); :meth:`linger` to leave time for the
    download; :meth:`shutdown` (or use it as a context manager).

    Parameters
    ----------
    config : MonitorConfig, optional
        Address and limits (default: 127.0.0.1:8765).
    report : callable, optional
        Called with a line for each incident when no session is running to log it (after the session
        ended), e.g. to print it on stderr.
    """

    def __init__(self, config: MonitorConfig | None = None, *, report: Callable[[str], None] | None = None) -> None:
        self.config = config or MonitorConfig()
        self.token: str | None = None if self.config.loopback else secrets.token_urlsafe(24)
        self.port: int | None = None
        self.pid: int | None = None
        self._report = report
        self._incidents: deque[tuple[str, str]] = deque(maxlen=256)
        self._feed: MonitorFeed | None = None
        self._pending_stop: str | None = None
        self._meta: dict[str, str] = {}
        self._proc: subprocess.Popen | None = None
        self._data_w: int | None = None
        self._ctrl: Any = None
        self._reader: threading.Thread | None = None
        self._ready = threading.Event()
        self._gone = threading.Event()
        self._page_seen = threading.Event()
        self._acks: queue.Queue[str] = queue.Queue()
        self._lock = threading.Lock()
        self._error: str | None = None
        self._closing = False

    # ------------------------------------------------------------------ life cycle
    def start(self) -> MonitorServer:
        """Start the server's process and wait until it listens (:attr:`port`, :attr:`url` are then known).

        Raises
        ------
        InputError
            When the address cannot be listened on (in use, not this machine's).
        """
        if self._proc is not None:
            return self
        require("websockets", "monitor", "the live monitor")  # its server process imports it: say so here
        data_r, data_w = os.pipe()
        ctrl_r, ctrl_w = os.pipe()
        back_r, back_w = os.pipe()
        try:
            fcntl.fcntl(data_w, fcntl.F_SETPIPE_SZ, 1 << 18)  # ~15 s of samples if the server stalls
        except (OSError, AttributeError):
            pass
        os.set_blocking(data_w, False)
        script = Path(monitor_server.__file__).resolve()
        try:
            self._proc = subprocess.Popen(
                [sys.executable, str(script), "--fds", f"{data_r},{ctrl_r},{back_w}"],
                pass_fds=(data_r, ctrl_r, back_w),
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
            )
        finally:
            for fd in (data_r, ctrl_r, back_w):
                os.close(fd)
        self.pid = self._proc.pid
        self._data_w = data_w
        self._ctrl = os.fdopen(ctrl_w, "w", buffering=1)
        self._reader = threading.Thread(
            target=self._read_back, args=(os.fdopen(back_r, "r"),), name="fesmpc-monitor-reader", daemon=True
        )
        self._reader.start()
        self._send({"type": "config", "config": asdict(self.config), "token": self.token})
        if not self._ready.wait(20.0) or self.port is None:
            error = self._error
            self.shutdown()
            if error is not None:
                raise InputError(f"the monitor cannot listen on {self.config.host}:{self.config.port}: {error}")
            raise FesmpcError("the monitor's server process did not start (see the messages above)")
        return self

    def shutdown(self) -> None:
        """Close every page's connection and end the server's process (idempotent)."""
        if self._proc is None or self._closing:
            return
        self._closing = True
        with self._lock:
            if self._feed is not None:
                self._feed.broken = True  # never write to a closed (and perhaps reused) descriptor
        try:
            self._send({"type": "shutdown"})
        except FesmpcError:
            pass
        try:
            self._proc.wait(5.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait(5.0)
        for f in (self._ctrl,):
            try:
                f.close()
            except OSError:
                pass
        if self._data_w is not None:
            os.close(self._data_w)
            self._data_w = None
        if self._reader is not None:
            self._reader.join(5.0)

    def __enter__(self) -> MonitorServer:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.shutdown()

    @property
    def url(self) -> str:
        """The page's address as another machine opens it (with the token where one is needed)."""
        host = self.config.host
        return self._url(socket.gethostname() if host in ("0.0.0.0", "::") else host)

    @property
    def local_url(self) -> str:
        """The page's address on this machine (the loopback where the server listens on every address)."""
        host = self.config.host
        return self._url("127.0.0.1" if host == "0.0.0.0" else "::1" if host == "::" else host)

    def _url(self, host: str) -> str:
        if ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{self.port}/" + (f"?token={self.token}" if self.token else "")

    def describe(self) -> dict[str, Any]:
        """For the session's metadata: where the monitor listened and whether a token was needed (never the
        token itself)."""
        return {
            "host": self.config.host,
            "port": self.port,
            "token_required": self.token is not None,
            "update_hz": self.config.update_hz,
        }

    # ------------------------------------------------------------------ sessions
    def begin(self, metadata: Mapping[str, Any], *, mode: str = "live", speed: float = 1.0) -> MonitorFeed:
        """Start showing a session (or a replay): the pages' plots are cleared; returns the session's feed.

        A STOP pressed on a page while the server waited for the session is kept: the session stops at its
        first sample, before any stimulation.

        Parameters
        ----------
        metadata : mapping
            The session's metadata (participant, protocol, controller, plant, rig are shown).
        mode : {"live", "replay"}
            A live session (a page can stop it) or a log played back (nothing to stop).
        speed : float
            Replay speed (1: real time) [-], shown on the page.

        Raises
        ------
        FesmpcError
            The server's process is not running (the session must not start without the STOP it was
            promised).
        """
        if mode not in ("live", "replay"):
            raise InputError(f"`mode` must be 'live' or 'replay', got {mode!r}")
        if self._data_w is None or self._gone.is_set():
            raise FesmpcError("the monitor's server is not running; the session does not start without it")
        self._meta = _page_meta(metadata)
        with self._lock:
            stop = self._pending_stop if mode == "live" else None
            self._pending_stop = None
            feed = MonitorFeed(self._data_w, COLUMNS, self._incidents, blocking=mode == "replay", stop_reason=stop)
            self._feed = feed
        self._command(
            {
                "type": "begin",
                "meta": self._meta,
                "mode": mode,
                "speed": float(speed),
                "columns": list(COLUMNS),
                "stop_requested": stop is not None,
            }
        )
        return feed

    def end(self, stop_reason: str, folder: str | Path | None = None, files: Sequence[str | Path] = ()) -> None:
        """The session is over: the pages say why, and offer ``folder`` (and ``files``) as one zip.

        The server's process reads the files before this returns (they may be deleted afterwards).

        Parameters
        ----------
        stop_reason : str
            ``"completed"`` or why the session stopped.
        folder : str or Path, optional
            The result folder (as ``fesmpc run --out`` writes it).
        files : sequence of str or Path
            More files for the zip (the session log), beside the folder's contents.
        """
        name = "-".join(["fesmpc", *(self._meta[k] for k in ("protocol", "participant") if k in self._meta)])
        name = re.sub(r"[^A-Za-z0-9_.-]+", "_", name) + time.strftime("-%Y%m%d-%H%M%S")
        with self._lock:
            if self._feed is not None:
                self._feed.closed = True
        if self._gone.is_set():
            return
        self._command(
            {
                "type": "end",
                "reason": str(stop_reason),
                "name": name,
                "folder": None if folder is None else str(Path(folder).resolve()),
                "files": [str(Path(f).resolve()) for f in files],
            }
        )

    def linger(self, seconds: float) -> None:
        """Keep serving (the download) for ``seconds`` [s], or until Ctrl-C or the server's end.

        Parameters
        ----------
        seconds : float
            How long [s] (0: return at once).
        """
        if seconds > 0:
            try:
                self._gone.wait(seconds)
            except KeyboardInterrupt:
                pass

    def wait_for_page(self, timeout: float | None = None) -> bool:
        """Wait until a page has connected (a replay starts then); whether one did.

        Parameters
        ----------
        timeout : float, optional
            Longest wait [s] (None: no limit).
        """
        try:
            return self._page_seen.wait(timeout)
        except KeyboardInterrupt:
            return False

    # ------------------------------------------------------------------ the pipes
    def _send(self, msg: dict[str, Any]) -> None:
        try:
            self._ctrl.write(json.dumps(msg) + "\n")
        except (OSError, ValueError, AttributeError) as err:
            raise FesmpcError(f"the monitor's server process is gone ({err})") from None

    def _command(self, msg: dict[str, Any]) -> None:
        """Send a control line and wait for the server's process to have done it."""
        self._send(msg)
        while True:
            try:
                what = self._acks.get(timeout=10.0)
            except queue.Empty:
                raise FesmpcError(f"the monitor's server process did not answer {msg['type']!r} within 10 s") from None
            if what == msg["type"]:
                return
            if what == "":  # the process ended
                raise FesmpcError("the monitor's server process ended")

    def _incident(self, kind: str, detail: str) -> None:
        feed = self._feed
        if feed is not None and feed.closed:  # no session to log it: say it (or drop it)
            if self._report is not None:
                self._report(f"monitor: {kind}: {detail}")
        else:
            self._incidents.append((kind, detail))

    def _read_back(self, back: Any) -> None:
        """The monitor's reader thread: the server's messages (ready, acknowledgements, incidents, STOP)."""
        with back:
            for line in back:
                try:
                    msg = json.loads(line)
                except ValueError:
                    continue
                kind = msg.get("type")
                if kind == "ready":
                    self.port = int(msg["port"])
                    self._ready.set()
                elif kind == "error":
                    self._error = str(msg.get("message"))
                    self._ready.set()
                elif kind == "ack":
                    self._acks.put(str(msg.get("what")))
                elif kind == "incident":
                    self._incident(str(msg.get("kind")), str(msg.get("detail")))
                elif kind == "stop":
                    with self._lock:
                        if self._feed is None:
                            self._pending_stop = STOP_REASON
                        elif not self._feed.closed:
                            self._feed.request_stop(STOP_REASON)
                elif kind == "page":
                    self._page_seen.set()
        # the process ended
        self._gone.set()
        self._ready.set()
        self._acks.put("")
        if not self._closing:
            with self._lock:
                feed = self._feed
                if feed is not None and not feed.closed:
                    self._incidents.append(("monitor_error", SERVER_GONE + "; the session stops"))
                    feed.request_stop(SERVER_GONE)
