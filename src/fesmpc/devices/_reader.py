"""The life cycle shared by the streaming sensors (serial encoder, LSL, NI-DAQmx): a reader thread with a stop
event, closing that joins it, releases the device and reports a stuck thread, the event list drained under a
lock, and the context manager. Each sensor keeps its own device handling: what it opens, what its thread reads,
what it releases.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from typing import Any, Self

from .base import DeviceError, SensorBase

__all__ = ["_ReaderSensor"]


class _ReaderSensor(SensorBase, ABC):
    """A sensor whose reader thread keeps the newest sample (the base of the streaming sensors).

    A subclass defines ``start`` (it opens the device, then calls :meth:`_start_reader`), ``_run``, the thread's
    loop, which ends once ``_stop`` is set, and ``_release``, which closes the device (called by :meth:`close`
    after the thread stopped, and also when it is stuck unless ``_release_if_stuck`` is False). ``_lock``
    guards what the thread shares, ``_events`` included.

    Parameters
    ----------
    join_timeout_s : float
        How long :meth:`close` waits for the reader thread [s].
    stuck_message : str
        The message of the :class:`~fesmpc.devices.base.DeviceError` raised when it did not stop (it names
        the device).
    """

    #: Whether :meth:`close` releases the device while the reader thread is stuck in it.
    _release_if_stuck = True

    def __init__(self, join_timeout_s: float, stuck_message: str) -> None:
        self._join_timeout_s = join_timeout_s
        self._stuck_message = stuck_message
        self._events: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @abstractmethod
    def start(self) -> None:
        """Open the device and start the reader thread (each sensor's own)."""

    @abstractmethod
    def _run(self, *args: Any) -> None:
        """The reader thread's body (each sensor's own)."""

    @abstractmethod
    def _release(self) -> None:
        """Release the device once the thread has stopped (each sensor's own)."""

    def _start_reader(self, name: str, *args: Any) -> None:
        """Start the reader thread ``name`` on ``self._run(*args)``."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, args=args, name=name, daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the reader thread and release the device: the port, the inlet or the task (safe to call more
        than once).

        Raises
        ------
        DeviceError
            If the reader thread did not stop in time (the message names the device). A serial port or an
            NI-DAQmx task is closed anyway (which ends a read that hangs); an LSL inlet is left to the thread.
        """
        thread, self._thread = self._thread, None
        self._stop.set()
        stuck = False
        if thread is not None:
            thread.join(timeout=self._join_timeout_s)
            stuck = thread.is_alive()
        if self._release_if_stuck or not stuck:
            self._release()
        if stuck:
            raise DeviceError(self._stuck_message)

    def drain_events(self) -> list[dict[str, Any]]:
        """The events recorded since the last call, oldest first, for the rig to copy to the log.

        Returns
        -------
        list of dict
            Each ``{"kind": ..., "detail": ..., "t_host_s": ...}`` (``t_host_s`` on the monotonic clock [s]);
            the kinds a sensor records are listed in its documentation.
        """
        with self._lock:
            events, self._events = self._events, []
        return events

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
