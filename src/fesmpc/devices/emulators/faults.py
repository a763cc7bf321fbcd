"""Faults an emulator can be told to show, and the book that keeps them until they take effect.

A fault is injected with a time from which it is effective and, for the kinds that touch answers, a number of
answers it affects. What each kind does on the wire is described by the emulator that shows it
(:class:`~fesmpc.devices.emulators.rehastim2.RehaStim2Emulator`,
:class:`~fesmpc.devices.emulators.p24.P24Emulator`).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, replace

__all__ = ["ANSWER_FAULTS", "FaultBook", "FaultSpec"]

#: Kinds that act on what the emulator sends or answers, common to both emulators.
ANSWER_FAULTS: tuple[str, ...] = ("no_ack", "error_ack", "late_ack", "silent", "garbled")

#: How many answers (or events) each kind affects when ``count`` is not given (None: until cleared).
_DEFAULT_COUNT: dict[str, int | None] = {
    "no_ack": None,
    "silent": None,
    "error_ack": 1,
    "late_ack": 1,
    "garbled": 1,
}


@dataclass(frozen=True)
class FaultSpec:
    """One fault to show.

    Parameters
    ----------
    kind : str
        The fault (see the emulator for the kinds it knows).
    after_s : float
        When it becomes effective, counted from the emulator's ``start()`` [s] (0: at once).
    channel : int
        Channel concerned, counting from 1 (for electrode and other channel faults).
    code : int or None
        Result or error code to send (``error_ack``; the emulator's default if None).
    delay_s : float
        How late an answer comes (``late_ack``) [s].
    count : int or None
        How many answers or events it affects before it expires (None: the kind's default, 1 for
        ``error_ack``, ``late_ack``, ``garbled`` and channel faults, until cleared for ``no_ack`` and
        ``silent``).
    """

    kind: str
    after_s: float = 0.0
    channel: int = 1
    code: int | None = None
    delay_s: float = 0.3
    count: int | None = None


@dataclass
class _Armed:
    spec: FaultSpec
    at_s: float
    left: int | None


class FaultBook:
    """The faults injected into one emulator, thread-safe.

    Parameters
    ----------
    kinds : tuple of str
        The kinds this emulator knows; any other is refused with ``ValueError``.
    """

    def __init__(self, kinds: tuple[str, ...]) -> None:
        self.kinds = kinds
        self._armed: list[_Armed] = []
        self._lock = threading.Lock()

    def add(self, spec: FaultSpec, at_s: float) -> None:
        """Arm ``spec``, effective from monotonic time ``at_s`` [s]."""
        if spec.kind not in self.kinds:
            raise ValueError(f"unknown fault kind {spec.kind!r}; one of {', '.join(self.kinds)}")
        if spec.count is not None and spec.count < 1:
            raise ValueError(f"fault count must be at least 1, got {spec.count}")
        if spec.delay_s < 0:
            raise ValueError(f"late_ack delay must be >= 0 s, got {spec.delay_s}")
        left = spec.count if spec.count is not None else _DEFAULT_COUNT.get(spec.kind, 1)
        with self._lock:
            self._armed.append(_Armed(replace(spec), at_s, left))

    def clear(self, kind: str | None = None) -> None:
        """Disarm every fault (of ``kind`` only, if given)."""
        with self._lock:
            self._armed = [a for a in self._armed if kind is not None and a.spec.kind != kind]

    def active(self, kind: str, now_s: float, channel: int | None = None) -> FaultSpec | None:
        """The first armed fault of ``kind`` (on ``channel``, if given) effective at ``now_s`` [s], not consumed."""
        with self._lock:
            a = self._find(kind, now_s, channel)
            return a.spec if a else None

    def take(self, kind: str, now_s: float, channel: int | None = None) -> FaultSpec | None:
        """Like :meth:`active`, but consume one use of it (it expires when its count runs out)."""
        with self._lock:
            a = self._find(kind, now_s, channel)
            if a is None:
                return None
            if a.left is not None:
                a.left -= 1
                if a.left <= 0:
                    self._armed.remove(a)
            return a.spec

    def next_time(self, now_s: float) -> float:
        """The earliest time after ``now_s`` at which an armed fault becomes effective [s] (inf if none)."""
        with self._lock:
            later = [a.at_s for a in self._armed if a.at_s > now_s]
        return min(later, default=math.inf)

    def pending(self) -> list[tuple[str, float]]:
        """The armed faults as (kind, effective-from time [s])."""
        with self._lock:
            return [(a.spec.kind, a.at_s) for a in self._armed]

    def _find(self, kind: str, now_s: float, channel: int | None) -> _Armed | None:
        for a in self._armed:
            if a.spec.kind == kind and a.at_s <= now_s and (channel is None or a.spec.channel == channel):
                return a
        return None
