"""How an operator stops a session, and what the session raises when one does.

An emergency stop (SIGTERM, the stop file, a stop source such as the live monitor's STOP button) ends the
session loop with an :class:`EmergencyStop` whose :attr:`~EmergencyStop.cause` says which, after
stimulation was set to zero; Ctrl-C is Python's ``KeyboardInterrupt``. Callers tell the causes apart by the
typed cause, never by the message's text.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from typing import Protocol, runtime_checkable

__all__ = ["StopCause", "EmergencyStop", "StopSource"]


class StopCause(enum.Enum):
    """What stopped a session from outside (the value is for people)."""

    #: The process was told to end (``kill``, a service manager): it should end, not linger.
    SIGTERM = "SIGTERM received"
    #: The stop file named by the session's options appeared.
    STOP_FILE = "stop file found"
    #: A stop source asked (the live monitor's STOP).
    STOP_SOURCE = "a stop source asked"


class EmergencyStop(Exception):
    """The operator stopped the session; stimulation is off.

    Parameters
    ----------
    reason : str
        What happened, for the log and the operator (e.g. ``"stopped from the monitor"``).
    cause : StopCause
        Which way of stopping it was.
    """

    def __init__(self, reason: str, cause: StopCause) -> None:
        super().__init__(reason)
        self.reason = reason
        self.cause = cause


@runtime_checkable
class StopSource(Protocol):
    """One more way for the operator to stop a session, beside SIGTERM and the stop file (the live monitor's
    STOP button). Both methods are called from the loop's thread and must return at once.

    The loop asks :meth:`stop_requested` before every sample and again when the sample's deadline has come,
    before the controller runs: a request that reached the loop is obeyed within one control period (the
    sample in progress, if any, is the last one), by an :class:`EmergencyStop` with the reason given and the
    cause :attr:`StopCause.STOP_SOURCE`, which sets stimulation to zero on the way out. :meth:`drain_events`
    hands over the source's own incidents (a refused connection, a dropped message), which become events in
    the log.
    """

    def stop_requested(self) -> str | None:
        """The reason to stop now (e.g. ``"stopped from the monitor"``), or None to go on."""
        ...

    def drain_events(self) -> Sequence[tuple[str, str]]:
        """The incidents since the last call, as ``(kind, detail)`` pairs (empty: nothing new)."""
        ...
