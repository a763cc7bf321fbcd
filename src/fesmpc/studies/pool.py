"""Local worker processes for a population study, each trial under a deadline.

``ProcessPoolExecutor`` can neither stop one task nor survive one dead worker (the whole pool breaks). Here
every worker is a spawned process with a pipe of its own: it runs one trial at a time and sends back its row.
A trial still running at its deadline has its worker killed and replaced, and becomes a failed row that says
so; a worker that dies (the operating system's OOM killer, a crash in compiled code) loses only its own trial
(no row: a rerun runs it) and is replaced; every worker ends with the study's process.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from typing import Any

__all__ = ["TimedPool", "Outcome"]


@dataclass(frozen=True)
class Outcome:
    """What became of one payload.

    Attributes
    ----------
    payload : dict
        The payload given.
    row : dict or None
        The function's result (None if there is none).
    problem : str
        ``""`` (a result), ``"timeout"`` (killed at its deadline) or ``"lost"`` (its worker died).
    detail : str
        What happened, for people.
    """

    payload: dict[str, Any]
    row: dict[str, Any] | None
    problem: str = ""
    detail: str = ""


def _worker_main(conn: Connection, fn: Callable[[dict[str, Any]], dict[str, Any]], ppid: int) -> None:
    """A worker: ends with its parent; runs ``fn`` on each payload received, sends back the result."""
    import threading

    def watch() -> None:
        while os.getppid() == ppid:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()
    conn.send("ready")  # started and ``fn`` imported: a payload's deadline counts from here on
    while True:
        try:
            payload = conn.recv()
        except EOFError:
            return
        if payload is None:
            return
        conn.send(fn(payload))


class _Worker:
    """One worker process, its pipe, and the payload it runs (with its deadline)."""

    def __init__(self, ctx: Any, fn: Callable[[dict[str, Any]], dict[str, Any]]) -> None:
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, fn, os.getpid()), daemon=True)
        self.proc.start()
        child.close()
        self.payload: dict[str, Any] | None = None
        self.deadline = math.inf

    def wait_ready(self, timeout_s: float = 120.0) -> None:
        """Block until the process has started and imported its function (its "ready")."""
        try:
            ready = self.conn.poll(timeout_s) and self.conn.recv() == "ready"
        except (EOFError, OSError):  # it died while starting
            ready = False
        if not ready:
            self.kill()
            raise RuntimeError(f"a study worker did not start within {timeout_s:g} s (exit code {self.proc.exitcode})")

    def give(self, payload: dict[str, Any], timeout_s: float | None) -> bool:
        """Send ``payload``; False if the worker is gone (its pipe broken): then it holds nothing."""
        try:
            self.conn.send(payload)
        except OSError:
            return False
        self.payload = payload
        self.deadline = math.inf if timeout_s is None else time.monotonic() + timeout_s
        return True

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(timeout=5)
        self.conn.close()


class TimedPool:
    """``workers`` spawned processes running ``fn`` on payloads, each under ``timeout_s``.

    Parameters
    ----------
    fn : callable
        A module-level function (picklable) of one payload dict, returning a dict; it should not raise (a
        study's ``run_trial`` turns every error into a failed row).
    workers : int
        Worker processes, >= 1.
    timeout_s : float or None
        Longest time one payload may run [s] (None: no limit).
    """

    def __init__(
        self, fn: Callable[[dict[str, Any]], dict[str, Any]], workers: int, timeout_s: float | None = None
    ) -> None:
        if not (isinstance(workers, int) and workers >= 1):
            raise ValueError(f"`workers` must be an integer >= 1, got {workers!r}")
        if timeout_s is not None and not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"`timeout_s` must be None or a finite number > 0 s, got {timeout_s!r}")
        self.fn, self.workers, self.timeout_s = fn, workers, timeout_s
        #: Workers started in all (replacements included).
        self.started = 0

    def _new(self, ctx: Any) -> _Worker:
        self.started += 1
        w = _Worker(ctx, self.fn)
        w.wait_ready()
        return w

    def _feed(self, ctx: Any, pool: list[_Worker], i: int, todo: list[dict[str, Any]]) -> None:
        """Give worker ``i`` the next payload, replacing it while it turns out to be gone (its pipe broken)."""
        while todo and not pool[i].give(todo[-1], self.timeout_s):
            pool[i].kill()
            pool[i] = self._new(ctx)
        if pool[i].payload is not None:
            todo.pop()

    def run(self, payloads: Sequence[dict[str, Any]]) -> Iterator[Outcome]:
        """Run every payload; yield each :class:`Outcome` as it comes (in completion order). Every worker is
        killed when the generator ends, however it ends (exhausted, closed, or an exception)."""
        ctx = multiprocessing.get_context("spawn")
        todo = list(reversed(payloads))
        pool: list[_Worker] = []
        try:
            pool.extend(_Worker(ctx, self.fn) for _ in range(min(self.workers, len(todo))))
            self.started += len(pool)
            for w in pool:  # started together, then each waited for
                w.wait_ready()
            for i in range(len(pool)):
                self._feed(ctx, pool, i, todo)
            while any(w.payload is not None for w in pool):
                busy = [w for w in pool if w.payload is not None]
                wait_s = max(0.0, min(w.deadline for w in busy) - time.monotonic())
                ready = set(wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=min(wait_s, 1.0)))
                now = time.monotonic()
                for i, w in enumerate(pool):
                    if w.payload is None:
                        continue
                    out: Outcome | None = None
                    if w.conn in ready:
                        try:
                            out = Outcome(w.payload, w.conn.recv())
                        except (EOFError, OSError):
                            out = None  # died while sending: handled as dead below
                    dead = w.proc.sentinel in ready or not w.proc.is_alive()
                    if out is None and dead:
                        w.proc.join(timeout=1)  # reaped: its exit code is known
                        out = Outcome(
                            w.payload, None, "lost", f"its worker process ended (exit code {w.proc.exitcode})"
                        )
                    if out is None and now >= w.deadline:
                        out = Outcome(
                            w.payload, None, "timeout", f"still running after {self.timeout_s:g} s: worker killed"
                        )
                    if out is None:
                        continue
                    if out.problem or dead:  # gone or hung (or died right after its row): a fresh one takes over
                        w.kill()
                        w = pool[i] = self._new(ctx)
                    w.payload, w.deadline = None, math.inf
                    self._feed(ctx, pool, i, todo)
                    yield out
        finally:
            for w in pool:
                try:
                    if w.payload is None and w.proc.is_alive():
                        w.conn.send(None)  # idle: asked to end
                except OSError:
                    pass
                w.kill()
