"""Taps: outputs that watch a session without ever blocking it (an LSL outlet; the live monitor).

The loop hands each tap every recorded sample and every event as it happens. A tap must return at once (push
into a buffer, drop rather than wait); one that raises is dropped for the rest of the session, with an event
saying so, and the session goes on.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

from ..extras import require

__all__ = ["Tap", "LslTap", "LSL_CHANNELS"]

#: The channels of the LSL sample stream: (name, unit, TimeSeries field, scale from SI).
LSL_CHANNELS: tuple[tuple[str, str, str, float], ...] = (
    ("angle", "deg", "theta", 180.0 / math.pi),
    ("reference", "deg", "theta_ref", 180.0 / math.pi),
    ("current", "mA", "current_mA", 1.0),
    ("stimulation", "normalised", "u", 1.0),
    ("activation_est", "normalised", "a_est", 1.0),
    ("torque", "Nm", "torque", 1.0),
)


@runtime_checkable
class Tap(Protocol):
    """Receives the session's samples and events; every method returns at once."""

    def sample(self, k: int, row: Mapping[str, float]) -> None:
        """One recorded sample (``row``: every TimeSeries field, SI units)."""

    def event(self, event: Mapping[str, Any]) -> None:
        """One event (``k``, ``t``, ``kind``, ``detail``)."""

    def close(self) -> None:
        """The session ended."""


class LslTap:
    """Publishes the session as two Lab Streaming Layer streams, so a lab records it beside EMG and motion
    capture (LabRecorder, XDF): ``{name}`` (type ``FES``, 100 Hz, the :data:`LSL_CHANNELS` in their units) and
    ``{name}_events`` (type ``Markers``, one string per supervisor event: ``kind: detail``).

    Parameters
    ----------
    name : str
        Name of the sample stream (the marker stream gets ``_events`` appended).
    rate_hz : float
        Nominal rate of the sample stream [Hz] (the control rate).
    source_id : str
        LSL source id (lets a recorder reconnect to the same stream after a restart).
    """

    def __init__(self, name: str = "fesmpc", *, rate_hz: float = 100.0, source_id: str = "fesmpc-session") -> None:
        pylsl = require("pylsl", "hardware", "the LSL outlet (--lsl)")
        self._pylsl = pylsl
        info = pylsl.StreamInfo(name, "FES", len(LSL_CHANNELS), rate_hz, "double64", source_id)
        chans = info.desc().append_child("channels")
        for label, unit, _, _ in LSL_CHANNELS:
            ch = chans.append_child("channel")
            ch.append_child_value("label", label)
            ch.append_child_value("unit", unit)
        info.desc().append_child_value("manufacturer", "fesmpc")
        self.outlet = pylsl.StreamOutlet(info)
        markers = pylsl.StreamInfo(
            f"{name}_events", "Markers", 1, pylsl.IRREGULAR_RATE, "string", source_id + "-events"
        )
        self.markers = pylsl.StreamOutlet(markers)
        self._buf = [0.0] * len(LSL_CHANNELS)

    def sample(self, k: int, row: Mapping[str, float]) -> None:
        """Push one sample (a copy into liblsl's buffer: it does not wait for any consumer).

        Parameters
        ----------
        k : int
            Sample index [-].
        row : mapping of str to float
            The sample's TimeSeries fields (SI units).
        """
        buf = self._buf
        for i, (_, _, field, scale) in enumerate(LSL_CHANNELS):
            buf[i] = row[field] * scale
        self.outlet.push_sample(buf)

    def event(self, event: Mapping[str, Any]) -> None:
        """Push one event as a marker string ``kind: detail``.

        Parameters
        ----------
        event : mapping
            The event (``kind``, ``detail``).
        """
        self.markers.push_sample([f"{event.get('kind', '?')}: {event.get('detail', '')}"])

    def close(self) -> None:
        """Nothing to flush (liblsl sends what it has); the outlets close when the tap is dropped."""
