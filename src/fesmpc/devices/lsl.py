"""An angle or torque published as a Lab Streaming Layer stream, read with an LSL inlet (``pylsl``).

:class:`LslSensor` resolves one stream by name (and type, if given), opens an inlet and pulls chunks in a
background thread, keeping the newest sample of one channel, converted to SI. Its ``t_device_s`` is the
sample's LSL time stamp mapped onto this computer's LSL clock (``time_correction``), so a sample's age is
measured from when it was taken, not when it arrived. :func:`list_lsl_streams` lists what is visible.

Choices: the inlet does not recover a lost stream by itself (``recover=False``): a stream that disappears
stays stale and the supervisor stops the session, rather than reconnecting silently to a restarted source
whose zero may differ. LSL has no sequence numbers, so samples carry ``seq=-1``; when the stream declares a
nominal rate, a time stamp step longer than three periods is recorded as a ``sensor_gap`` event.
"""

from __future__ import annotations

import math
import time
from typing import Any

from ..errors import InputError
from ..extras import require
from ._reader import _ReaderSensor
from .base import DeviceError, SensorSample

__all__ = ["UNITS", "LslSensor", "list_lsl_streams"]

#: Units a stream's channel may be in: (quantity, factor to SI).
UNITS: dict[str, tuple[str, float]] = {
    "deg": ("angle", math.pi / 180.0),
    "rad": ("angle", 1.0),
    "Nm": ("torque", 1.0),
}


def _pylsl() -> Any:
    try:
        return require("pylsl", "hardware", "LSL streams")
    except RuntimeError as e:  # pylsl found no liblsl
        raise DeviceError(f"LSL streams need pylsl with its liblsl ({e})") from e


#: LSL's channel formats, by their number in liblsl.
_FORMATS = ("undefined", "float32", "double64", "string", "int32", "int16", "int8", "int64")
_NUMERIC = frozenset(_FORMATS) - {"undefined", "string"}


def _format_name(info: Any) -> str:
    code = info.channel_format()
    return _FORMATS[code] if 0 <= code < len(_FORMATS) else f"format {code}"


def _describe(info: Any) -> dict[str, Any]:
    return {
        "name": info.name(),
        "type": info.type(),
        "channel_count": info.channel_count(),
        "nominal_srate_hz": info.nominal_srate(),
        "channel_format": _format_name(info),
        "source_id": info.source_id(),
        "hostname": info.hostname(),
        "uid": info.uid(),
    }


def list_lsl_streams(timeout_s: float = 1.0) -> list[dict[str, Any]]:
    """The LSL streams visible on the network (for ``fesmpc devices``).

    Parameters
    ----------
    timeout_s : float
        How long to listen for streams [s].

    Returns
    -------
    list of dict
        One per stream, sorted by name: ``name``, ``type``, ``channel_count``, ``nominal_srate_hz`` [Hz],
        ``channel_format``, ``source_id``, ``hostname``, ``uid``.
    """
    pylsl = _pylsl()
    infos = pylsl.resolve_streams(wait_time=float(timeout_s))
    return sorted((_describe(i) for i in infos), key=lambda d: (d["name"], d["hostname"], d["uid"]))


class LslSensor(_ReaderSensor):
    """One channel of an LSL stream as a :class:`~fesmpc.devices.base.Sensor` (rig file: ``stream``,
    ``channel``, ``unit``, ``timeout_s``).

    Its events (see :meth:`drain_events`): ``sensor_gap`` (a time stamp step longer than three nominal
    periods) and ``sensor_lost`` (the stream is gone: no more samples).

    Parameters
    ----------
    stream : str
        Name of the LSL stream (e.g. "KneeAngle").
    channel : int
        Channel of the stream to read, counting from 0.
    unit : str
        Unit of that channel: "deg" or "rad" (quantity "angle") or "Nm" (quantity "torque"); converted to SI.
    timeout_s : float
        Longest wait for the stream to appear, for the inlet to open and for the first clock offset [s].
    stream_type : str or None
        If given, the stream's LSL type must match as well (e.g. "Angle").
    stale_after_s : float
        A sample older than this (by its LSL time stamp, or by its arrival) is stale [s].
    pull_timeout_s : float
        Timeout of each pull in the reader thread (and so the longest it takes to notice :meth:`close`) [s].
    """

    def __init__(
        self,
        stream: str,
        *,
        channel: int = 0,
        unit: str = "deg",
        timeout_s: float = 2.0,
        stream_type: str | None = None,
        stale_after_s: float = 0.05,
        pull_timeout_s: float = 0.01,
    ) -> None:
        if unit not in UNITS:
            raise InputError(f"`unit` must be one of {', '.join(UNITS)}, got {unit!r}")
        if not (isinstance(channel, int) and channel >= 0):
            raise InputError(f"`channel` must be an integer >= 0, got {channel!r}")
        if not timeout_s > 0:
            raise InputError(f"`timeout_s` must be > 0 s, got {timeout_s!r}")
        if not stale_after_s > 0:
            raise InputError(f"`stale_after_s` must be > 0 s, got {stale_after_s!r}")
        if not 0 < pull_timeout_s <= 1.0:
            raise InputError(f"`pull_timeout_s` must be in (0, 1] s, got {pull_timeout_s!r}")
        self.stream = stream
        self.channel = channel
        self.unit = unit
        self.quantity, self._scale = UNITS[unit]
        self.timeout_s = float(timeout_s)
        self.stream_type = stream_type
        self.stale_after_s = float(stale_after_s)
        self.pull_timeout_s = float(pull_timeout_s)
        #: Description of the stream opened (see :func:`list_lsl_streams`), after :meth:`start`.
        self.info: dict[str, Any] = {}
        #: Samples received [-].
        self.samples = 0
        super().__init__(self.pull_timeout_s + 1.0, f"the LSL reader thread of {stream!r} did not stop within 1 s")
        self._inlet: Any = None
        self._n = 0
        self._consumed = 0
        self._value = math.nan
        self._t_sample = math.nan  # LSL time stamp + clock offset: on this computer's LSL clock [s]
        self._t_host = math.nan

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Resolve the stream, open an inlet and start the reader thread (does nothing if started already).

        Raises
        ------
        DeviceError
            If no such stream is visible within ``timeout_s`` (the message lists the streams that are), more
            than one is, the channel does not exist, or the inlet cannot be opened in time.
        """
        if self._thread is not None:
            return
        pylsl = _pylsl()
        info = self._resolve(pylsl)
        if self.channel >= info.channel_count():
            raise DeviceError(
                f"LSL stream {self.stream!r} has {info.channel_count()} channel(s); "
                f"channel {self.channel} (counting from 0) does not exist"
            )
        if _format_name(info) not in _NUMERIC:
            raise DeviceError(f"LSL stream {self.stream!r} carries {_format_name(info)} samples, not numbers")
        inlet = pylsl.StreamInlet(info, max_buflen=1, recover=False)
        try:
            inlet.open_stream(timeout=self.timeout_s)
            self._offset = inlet.time_correction(timeout=self.timeout_s)
        except Exception as e:  # pylsl raises TimeoutError or LostError
            inlet.close_stream()
            raise DeviceError(f"cannot open LSL stream {self.stream!r} within {self.timeout_s} s: {e!r}") from e
        self.info = _describe(info)
        self._inlet = inlet
        self._local_clock = pylsl.local_clock
        self._srate = info.nominal_srate()
        self._start_reader(f"LslSensor({self.stream})")

    def _resolve(self, pylsl: Any) -> Any:
        resolver = pylsl.ContinuousResolver(forget_after=max(1.0, self.timeout_s))
        try:
            deadline = time.monotonic() + self.timeout_s
            while True:
                seen = resolver.results()
                found = [
                    i
                    for i in seen
                    if i.name() == self.stream and (self.stream_type is None or i.type() == self.stream_type)
                ]
                if len(found) > 1:
                    where = ", ".join(f"{i.hostname()}/{i.source_id() or i.uid()}" for i in found)
                    raise DeviceError(
                        f"{len(found)} LSL streams named {self.stream!r} are visible ({where}); "
                        "give `stream_type` or stop the other one"
                    )
                if found:
                    return found[0]
                if time.monotonic() >= deadline:
                    visible = ", ".join(sorted(f"{i.name()!r} (type {i.type()!r})" for i in seen)) or "none"
                    kind = f" of type {self.stream_type!r}" if self.stream_type is not None else ""
                    raise DeviceError(
                        f"no LSL stream named {self.stream!r}{kind} visible within "
                        f"{self.timeout_s} s; visible: {visible}"
                    )
                time.sleep(0.05)
        finally:
            del resolver

    _release_if_stuck = False  # a stuck thread may be in a pull: leave the inlet to it

    def _release(self) -> None:  # close the inlet (``close``, inherited, stops the thread first)
        if self._inlet is not None:
            self._inlet.close_stream()
            self._inlet = None

    # ------------------------------------------------------------------ reading
    def read(self) -> SensorSample:
        """The newest sample, at once.

        Returns
        -------
        SensorSample
            ``value`` in SI [rad or N m] (NaN before the first sample), ``t_device_s`` the sample's LSL time
            stamp on this computer's LSL clock [s], ``seq`` -1; ``fresh`` False if nothing new arrived since
            the last read or the sample is older than ``stale_after_s``.
        """
        with self._lock:
            n, value, t_sample, t_host = self._n, self._value, self._t_sample, self._t_host
        if n == 0:
            return SensorSample(math.nan, math.nan, math.nan, -1, False, 0)
        new, self._consumed = n != self._consumed, n
        age = max(time.monotonic() - t_host, self._local_clock() - t_sample)
        return SensorSample(value, t_sample, t_host, -1, new and age <= self.stale_after_s, 0)

    def _run(self) -> None:
        inlet, ch, scale = self._inlet, self.channel, self._scale
        max_step = 3.0 / self._srate if self._srate > 0 else math.inf
        next_correction = time.monotonic() + 1.0
        last_stamp = math.nan
        while not self._stop.is_set():
            try:
                # pull_chunk waits its whole timeout unless max_samples arrive: wait for one sample, then take
                # what else is there at once
                sample, stamp = inlet.pull_sample(timeout=self.pull_timeout_s)
                if stamp is None:
                    chunk, stamps = [], []
                else:
                    chunk, stamps = inlet.pull_chunk(timeout=0.0, max_samples=1024)
                    chunk.insert(0, sample)
                    stamps.insert(0, stamp)
                if time.monotonic() >= next_correction:  # instant after the first call (liblsl updates it)
                    self._offset = inlet.time_correction(timeout=self.pull_timeout_s)
                    next_correction = time.monotonic() + 1.0
            except TimeoutError:
                continue
            except Exception as e:  # noqa: BLE001 - safety: pylsl.LostError or any liblsl failure ends the stream (see the module doc), an event; the supervisor stops stimulation on the stale sample
                with self._lock:
                    self._events.append(
                        {
                            "kind": "sensor_lost",
                            "detail": f"LSL stream {self.stream!r} lost: {e!r}; no more samples",
                            "t_host_s": time.monotonic(),
                        }
                    )
                return
            if not stamps:
                continue
            t_host = time.monotonic()
            for stamp in stamps:
                if stamp - last_stamp > max_step:
                    with self._lock:
                        self._events.append(
                            {
                                "kind": "sensor_gap",
                                "detail": f"LSL stream {self.stream!r}: "
                                f"{stamp - last_stamp:.3f} s between samples (nominal "
                                f"{1.0 / self._srate:.4f} s)",
                                "t_host_s": t_host,
                            }
                        )
                last_stamp = stamp
            with self._lock:
                self._value = float(chunk[-1][ch]) * scale
                self._t_sample = stamps[-1] + self._offset
                self._t_host = t_host
                self._n += len(stamps)
                self.samples += len(stamps)
