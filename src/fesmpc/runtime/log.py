"""Crash-safe session logs: metadata first, then every sample streamed to disk as it happens.

The log is JSON Lines: a ``metadata`` record (with the column names), then ``sample`` records (one list of
numbers per sample, in the columns' order), ``event`` records as they happen, and a final ``summary``. Writes
are flushed to the operating system at least every ``flush_interval_s`` (100 ms) and at every event, so a
process killed with SIGKILL leaves a log that reads back up to its last flush; a torn last line is ignored.
A finished log converts to the result folder of :meth:`fesmpc.results.TrialResult.save`.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..defaults import DT_S
from ..errors import InputError, PathExistsError, PathNotFoundError
from ..results import Metrics, TimeSeries, TrialResult
from ..results.metrics import compute_metrics
from ..results.series import FIELDS, MOTOR_FIELDS

__all__ = ["SessionLog", "LogContents", "read_log", "log_to_result", "LOG_FORMAT"]

LOG_FORMAT = "fesmpc-log-1"
#: The sample records' columns that a log may have: the :class:`~fesmpc.results.TimeSeries` fields, in order.
COLUMNS: tuple[str, ...] = FIELDS
#: The columns of a session without a knee motor (its log is what it was before the motor existed).
STIMULATION_COLUMNS: tuple[str, ...] = tuple(c for c in FIELDS if c not in MOTOR_FIELDS)


class SessionLog:
    """Writer of a session log.

    Parameters
    ----------
    path : str or Path
        File to create (an existing file is refused unless ``overwrite``).
    metadata : dict
        Written first (participant, protocol, controller settings, versions, seed, ...).
    flush_interval_s : float
        Longest time between flushes [s].
    overwrite : bool
        Replace an existing file.
    columns : sequence of str
        The fields each sample record holds, in order (default: a session without a knee motor; a hybrid
        session's log has every field of :data:`COLUMNS`).
    """

    def __init__(
        self,
        path: str | Path,
        metadata: dict[str, Any],
        *,
        flush_interval_s: float = 0.1,
        overwrite: bool = False,
        columns: Sequence[str] = STIMULATION_COLUMNS,
    ) -> None:
        unknown = [c for c in columns if c not in COLUMNS]
        if unknown:
            raise InputError(f"log columns {unknown} are not time-series fields ({', '.join(COLUMNS)})")
        self.columns = tuple(columns)
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise PathExistsError(f"log file {self.path} exists; choose another path")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.flush_interval_s = float(flush_interval_s)
        self._fh = open(self.path, "w", buffering=1 << 16)
        self._last_flush = time.monotonic()
        self.samples = 0
        head = {"type": "metadata", "format": LOG_FORMAT, "columns": list(self.columns), "metadata": metadata}
        self._fh.write(json.dumps(head, default=str) + "\n")
        self.flush()

    def flush(self) -> None:
        """Hand everything written so far to the operating system."""
        self._fh.flush()
        self._last_flush = time.monotonic()

    def sample(self, row: Mapping[str, float]) -> None:
        """Append one sample.

        Parameters
        ----------
        row : mapping of str to float
            The sample's value of every field of :attr:`columns`, by name (units of :class:`TimeSeries`).
        """
        self._fh.write('{"type":"sample","v":' + json.dumps([float(row[c]) for c in self.columns]) + "}\n")
        self.samples += 1
        if time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush()

    def event(self, event: dict[str, Any]) -> None:
        """Append an event and flush at once."""
        self._fh.write(json.dumps({"type": "event", **event}, default=str) + "\n")
        self.flush()

    def close(self, summary: dict[str, Any] | None = None) -> None:
        """Write the summary, flush, sync to disk and close (idempotent)."""
        if self._fh.closed:
            return
        if summary is not None:
            self._fh.write(json.dumps({"type": "summary", **summary}, default=str) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()


@dataclass
class LogContents:
    """A log read back.

    Attributes
    ----------
    metadata : dict
        The metadata record.
    series : TimeSeries
        All samples that reached the disk.
    events : list of dict
        Events.
    summary : dict or None
        The summary (None if the process died before writing it).
    """

    metadata: dict[str, Any]
    series: TimeSeries
    events: list[dict[str, Any]] = field(default_factory=list)
    summary: dict[str, Any] | None = None

    @property
    def complete(self) -> bool:
        """Whether the session ended normally (a summary was written)."""
        return self.summary is not None

    def overview(self) -> dict[str, Any]:
        """What ``fesmpc log show`` prints: ``samples``, ``duration_s``, ``events``, ``overruns`` and more."""
        s = self.series
        n = len(s)
        overruns = int((self.summary or {}).get("timing", {}).get("overruns", 0))
        if not self.summary and n:
            overruns = int(np.sum(np.nan_to_num(s.lateness) > DT_S))  # a sample started a period late
        kinds: dict[str, int] = {}
        for e in self.events:
            kinds[e.get("kind", "?")] = kinds.get(e.get("kind", "?"), 0) + 1
        return {
            "samples": n,
            "duration_s": float(s.t[-1] - s.t[0] + (s.t[1] - s.t[0] if n > 1 else 0.0)) if n else 0.0,
            "events": len(self.events),
            "event_kinds": kinds,
            "overruns": overruns,
            "complete": self.complete,
            "stop_reason": (self.summary or {}).get("stop_reason", "log ends without a summary (process died?)"),
            "participant": self.metadata.get("participant"),
            "protocol": self.metadata.get("protocol"),
            "controller": self.metadata.get("controller"),
            "rig": self.metadata.get("rig"),
        }


def read_log(path: str | Path) -> LogContents:
    """Read a log, tolerating a torn last line (a process killed mid-write).

    Parameters
    ----------
    path : str or Path
        The log file.
    """
    p = Path(path)
    if not p.is_file():
        raise PathNotFoundError(f"log file {p} does not exist")
    meta: dict[str, Any] | None = None
    rows: list[list[float]] = []
    events: list[dict[str, Any]] = []
    summary = None
    with open(p) as fh:
        lines = fh.read().split("\n")
    for i, line in enumerate(lines):
        if not line:
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            if i >= len(lines) - 2:  # torn last line
                break
            raise InputError(f"log file {p}: line {i + 1} is not valid JSON") from None
        kind = rec.get("type")
        if kind == "metadata":
            if rec.get("format") != LOG_FORMAT:
                raise InputError(f"log file {p}: format {rec.get('format')!r}, expected {LOG_FORMAT!r}")
            meta = rec
        elif kind == "sample":
            rows.append(rec["v"])
        elif kind == "event":
            events.append({k: v for k, v in rec.items() if k != "type"})
        elif kind == "summary":
            summary = {k: v for k, v in rec.items() if k != "type"}
    if meta is None:
        raise InputError(f"log file {p} has no metadata record (not a fesmpc log?)")
    cols = meta["columns"]
    data = np.array(rows, dtype=float).reshape(-1, len(cols))
    series = TimeSeries(**{c: data[:, i] for i, c in enumerate(cols) if c in COLUMNS})
    return LogContents(meta["metadata"], series, events, summary)


def log_to_result(path: str | Path, out_dir: str | Path | None = None, *, overwrite: bool = False) -> TrialResult:
    """Convert a log to a :class:`TrialResult` (metrics over the windows stored in its metadata).

    Parameters
    ----------
    path : str or Path
        The log file.
    out_dir : str or Path, optional
        Write the result folder here.
    overwrite : bool
        Allow a non-empty ``out_dir``.
    """
    log = read_log(path)
    meta = dict(log.metadata)
    windows = meta.get("windows", {})
    series = log.series
    transient = [tuple(w) for w in windows.get("transient", [])]
    steady = [tuple(w) for w in windows.get("steady", [])]
    current = tuple(windows.get("current", (series.t[0] if len(series) else 0.0, math.inf)))
    metrics: Metrics = compute_metrics(series, transient, steady, current)
    meta["log"] = {"path": str(path), "complete": log.complete, "summary": log.summary}
    result = TrialResult(series, metrics, meta, events=log.events)
    if out_dir is not None:
        result.save(out_dir, overwrite=overwrite)
    return result
