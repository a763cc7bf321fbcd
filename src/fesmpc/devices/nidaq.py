"""Angle and torque from an NI-DAQmx device: a quadrature encoder on a counter input, or a potentiometer or
torque cell on an analog input (optional: ``pip install "fesmpc[hardware]"`` plus NI's NI-DAQmx driver).

Both sensors are hardware-timed (``cfg_samp_clk_timing``, continuous) at ``sample_rate_hz``; a reader thread
reads the device buffer with ``read(number_of_samples_per_channel=..., timeout=...)`` and keeps the newest
sample. A sample's ``seq`` is its index since the task started and ``t_device_s`` that index over the sample
rate (the device's sample clock), so samples are numbered without gaps unless the device buffer overflowed,
which stops the stream (a ``sensor_port`` event, see ``drain_events``; the sensor goes stale).

``nidaqmx`` is imported only when a sensor starts: fesmpc imports and runs without it. A missing package or a
missing NI driver is a :class:`~fesmpc.devices.base.DeviceError` that says what to install.
"""

from __future__ import annotations

import math
import time
from abc import abstractmethod
from typing import Any

from ..errors import InputError
from ..extras import MissingExtraError, require
from ._reader import _ReaderSensor
from .base import DeviceError, SensorSample

__all__ = [
    "DRIVER_HINT",
    "INSTALL_HINT",
    "NidaqEncoder",
    "NidaqAnalog",
    "volts_to_angle_rad",
    "volts_to_torque_Nm",
    "encoder_deg_to_angle_rad",
]

#: How to install NI's driver (the package nidaqmx alone cannot reach a device).
DRIVER_HINT = (
    "NI's NI-DAQmx driver (python -m nidaqmx installdriver, or NI's installer; on Linux only the "
    "distributions and kernels NI supports)"
)
#: What to install for NI-DAQmx support.
INSTALL_HINT = f'the Python package nidaqmx (pip install "fesmpc[hardware]") and {DRIVER_HINT}'

_SAMPLES_NOT_YET_AVAILABLE = -200284  # DAQmx error: a read timed out before enough samples arrived
_TERMINALS = ("default", "rse", "nrse", "diff", "pseudo_diff")


def _import_nidaqmx() -> Any:
    try:
        nidaqmx = require("nidaqmx", "hardware", "NI-DAQmx sensors")
        require("nidaqmx.constants", "hardware", "NI-DAQmx sensors")
        require("nidaqmx.errors", "hardware", "NI-DAQmx sensors")
    except MissingExtraError as e:  # the package and NI's driver: both are the sensor's set-up
        raise DeviceError(f"NI-DAQmx sensors need {INSTALL_HINT}; {e}") from e
    return nidaqmx


def _new_task(nidaqmx: Any, name: str) -> Any:
    """A new ``nidaqmx.Task`` (tests replace this function with one that returns a stand-in)."""
    try:
        return nidaqmx.Task(name)
    except nidaqmx.errors.DaqNotFoundError as e:
        raise DeviceError(f"the NI-DAQmx driver is not installed on this computer; install {DRIVER_HINT}") from e
    except nidaqmx.errors.Error as e:
        raise DeviceError(f"cannot create the NI-DAQmx task {name!r}: {e}") from e


def encoder_deg_to_angle_rad(angle_deg: float, offset_deg: float = 0.0, invert: bool = False) -> float:
    """Knee angle from the angle DAQmx reports for an encoder channel.

    Parameters
    ----------
    angle_deg : float
        The channel's reading (DAQmx scales the count by ``360 / (4 * pulses_per_rev)``) [deg].
    offset_deg : float
        Knee angle when the channel reads 0 (at the start of the task) [deg].
    invert : bool
        True if the reading decreases as the knee flexes.

    Returns
    -------
    float
        Knee flexion angle [rad].
    """
    return math.radians(offset_deg + (-angle_deg if invert else angle_deg))


def volts_to_angle_rad(volts: float, volts_per_deg: float, offset_v: float = 0.0) -> float:
    """Knee angle from a potentiometer's voltage.

    Parameters
    ----------
    volts : float
        The voltage read [V].
    volts_per_deg : float
        Potentiometer gain (negative if the voltage falls as the knee flexes) [V/deg].
    offset_v : float
        Voltage at full extension (angle 0) [V].

    Returns
    -------
    float
        Knee flexion angle [rad].
    """
    return math.radians((volts - offset_v) / volts_per_deg)


def volts_to_torque_Nm(volts: float, Nm_per_volt: float, offset_v: float = 0.0) -> float:
    """Torque from a torque cell amplifier's voltage.

    Parameters
    ----------
    volts : float
        The voltage read [V].
    Nm_per_volt : float
        Torque cell gain (sign: extension torque positive) [N m / V].
    offset_v : float
        Voltage at zero torque [V].

    Returns
    -------
    float
        Torque [N m].
    """
    return (volts - offset_v) * Nm_per_volt


class _NidaqSensor(_ReaderSensor):
    """The task, the reader thread and the newest sample, common to both sensors (``what`` names the channel in
    the task's name and in messages)."""

    quantity = ""

    def __init__(self, what: str, sample_rate_hz: float, stale_after_s: float, samples_per_read: int | None) -> None:
        if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
            raise InputError(f"`sample_rate_hz` must be > 0 Hz, got {sample_rate_hz!r}")
        if not stale_after_s > 0:
            raise InputError(f"`stale_after_s` must be > 0 s, got {stale_after_s!r}")
        n = samples_per_read if samples_per_read is not None else max(1, round(sample_rate_hz * 0.002))
        if not (isinstance(n, int) and n >= 1):
            raise InputError(f"`samples_per_read` must be an integer >= 1, got {samples_per_read!r}")
        self.sample_rate_hz = float(sample_rate_hz)
        self.stale_after_s = float(stale_after_s)
        self.samples_per_read = n
        #: Longest a read waits: the time the samples take plus 50 ms [s].
        self.read_timeout_s = n / self.sample_rate_hz + 0.05
        super().__init__(self.read_timeout_s + 1.0, f"the NI-DAQmx reader thread of {what} did not stop in time")
        self._what = what
        self._task: Any = None
        self._n = 0  # samples read since the task started
        self._consumed = 0
        self._raw = math.nan
        self._t_host = math.nan

    @abstractmethod
    def _configure(self, task: Any, nidaqmx: Any) -> None:
        """Add the channel and the timing to ``task``."""

    @abstractmethod
    def _convert(self, raw: float) -> float:
        """The SI value of one raw sample."""

    def _timing_source(self) -> str:
        return ""

    def start(self) -> None:
        """Create and configure the task, start it and the reader thread (nothing if started already).

        Raises
        ------
        DeviceError
            If nidaqmx or NI's driver is missing (the message says what to install) or DAQmx refuses the
            configuration (the message names the channel).
        """
        if self._thread is not None:
            return
        nidaqmx = _import_nidaqmx()
        task = _new_task(nidaqmx, f"fesmpc {self._what}")
        try:
            self._configure(task, nidaqmx)
            task.timing.cfg_samp_clk_timing(
                self.sample_rate_hz,
                source=self._timing_source(),
                sample_mode=nidaqmx.constants.AcquisitionType.CONTINUOUS,
                samps_per_chan=max(1000, round(self.sample_rate_hz)),
            )  # buffer: 1 s at least
            task.start()
        except nidaqmx.errors.Error as e:
            task.close()
            raise DeviceError(f"NI-DAQmx refused {self._what}: {e}") from e
        self._task = task
        self._n = self._consumed = 0
        self._start_reader(f"Nidaq({self._what})", nidaqmx)

    def _release(self) -> None:  # stop and close the task (``close``, inherited, stops the thread first)
        task, self._task = self._task, None
        if task is not None:
            try:
                task.stop()
            finally:
                task.close()

    def read(self) -> SensorSample:
        """The newest sample, at once.

        Returns
        -------
        SensorSample
            ``value`` in SI [rad or N m] (NaN before the first sample), ``seq`` its index since the task
            started, ``t_device_s`` that index over the sample rate [s]; ``fresh`` False if nothing new arrived
            since the last read or the last read of the device buffer is older than ``stale_after_s``.
        """
        with self._lock:
            n, raw, t_host = self._n, self._raw, self._t_host
        if n == 0:
            return SensorSample(math.nan, math.nan, math.nan, -1, False, 0)
        new, self._consumed = n != self._consumed, n
        fresh = new and time.monotonic() - t_host <= self.stale_after_s
        return SensorSample(self._convert(raw), (n - 1) / self.sample_rate_hz, t_host, n - 1, fresh, 0)

    def _store(self, data: Any) -> None:
        values = data if isinstance(data, list) else [data]
        if values:
            with self._lock:
                self._raw = float(values[-1])
                self._t_host = time.monotonic()
                self._n += len(values)

    def _run(self, nidaqmx: Any) -> None:
        task = self._task
        while not self._stop.is_set():
            try:
                self._store(task.read(number_of_samples_per_channel=self.samples_per_read, timeout=self.read_timeout_s))
                backlog = task.in_stream.avail_samp_per_chan
                if backlog > 0:  # the thread fell behind: take the rest, so the newest sample is kept
                    self._store(task.read(number_of_samples_per_channel=backlog, timeout=0.0))
            except nidaqmx.errors.DaqError as e:
                if getattr(e, "error_code", None) == _SAMPLES_NOT_YET_AVAILABLE:
                    continue  # no sample in time: the sensor goes stale; try again
                if self._stop.is_set():
                    return  # the task was closed under the read
                with self._lock:
                    self._events.append(
                        {
                            "kind": "sensor_port",
                            "detail": f"NI-DAQmx {self._what} stopped: {e}",
                            "t_host_s": time.monotonic(),
                        }
                    )
                return


class NidaqEncoder(_NidaqSensor):
    """Knee angle from a quadrature encoder on an NI-DAQmx counter input (X4 decoding), a
    :class:`~fesmpc.devices.base.Sensor`.

    The counter starts at 0 when the task starts: the knee must be at ``offset_deg`` then.

    Parameters
    ----------
    counter : str
        Physical counter, e.g. "Dev1/ctr0" (A, B on its default terminals).
    pulses_per_rev : int
        Encoder lines (pulses per channel) per revolution of the knee axis [-]; X4 counts four edges per pulse.
    offset_deg : float
        Knee angle when the task starts [deg].
    invert : bool
        True if the count decreases as the knee flexes.
    sample_rate_hz : float
        Hardware sample rate [Hz].
    sample_clock_source : str
        Terminal of the sample clock ("" lets DAQmx choose; X-series counters need one, e.g.
        "/Dev1/ai/SampleClock" with an analog task running, or a PFI line).
    stale_after_s : float
        A sample older than this is stale [s].
    samples_per_read : int or None
        Samples per read of the device buffer (None: 2 ms worth) [-].
    """

    quantity = "angle"

    def __init__(
        self,
        counter: str,
        *,
        pulses_per_rev: int,
        offset_deg: float = 0.0,
        invert: bool = False,
        sample_rate_hz: float = 1000.0,
        sample_clock_source: str = "",
        stale_after_s: float = 0.05,
        samples_per_read: int | None = None,
    ) -> None:
        if not (isinstance(pulses_per_rev, int) and pulses_per_rev > 0):
            raise InputError(f"`pulses_per_rev` must be a positive integer, got {pulses_per_rev!r}")
        if not math.isfinite(offset_deg):
            raise InputError(f"`offset_deg` must be finite, got {offset_deg!r}")
        super().__init__(f"encoder on {counter}", sample_rate_hz, stale_after_s, samples_per_read)
        self.counter = counter
        self.pulses_per_rev = pulses_per_rev
        self.offset_deg = float(offset_deg)
        self.invert = bool(invert)
        self.sample_clock_source = sample_clock_source

    def _configure(self, task: Any, nidaqmx: Any) -> None:
        c = nidaqmx.constants
        task.ci_channels.add_ci_ang_encoder_chan(
            self.counter,
            decoding_type=c.EncoderType.X_4,
            zidx_enable=False,
            units=c.AngleUnits.DEGREES,
            pulses_per_rev=self.pulses_per_rev,
            initial_angle=0.0,
        )

    def _timing_source(self) -> str:
        return self.sample_clock_source

    def _convert(self, raw: float) -> float:
        return encoder_deg_to_angle_rad(raw, self.offset_deg, self.invert)


class NidaqAnalog(_NidaqSensor):
    """A potentiometer (angle) or a torque cell (torque) on an NI-DAQmx analog voltage input, a
    :class:`~fesmpc.devices.base.Sensor`. Give exactly one of ``volts_per_deg`` (quantity "angle") and
    ``Nm_per_volt`` (quantity "torque").

    Parameters
    ----------
    channel : str
        Physical channel, e.g. "Dev1/ai0".
    volts_per_deg : float or None
        Potentiometer gain [V/deg].
    Nm_per_volt : float or None
        Torque cell gain [N m / V].
    offset_v : float
        Voltage at angle 0 (full extension) or at zero torque [V].
    min_v, max_v : float
        Input range [V] (DAQmx picks the smallest gain range covering it).
    terminal : str
        Input configuration: "default", "rse", "nrse", "diff" or "pseudo_diff".
    sample_rate_hz : float
        Hardware sample rate [Hz].
    stale_after_s : float
        A sample older than this is stale [s].
    samples_per_read : int or None
        Samples per read of the device buffer (None: 2 ms worth) [-].
    """

    def __init__(
        self,
        channel: str,
        *,
        volts_per_deg: float | None = None,
        Nm_per_volt: float | None = None,
        offset_v: float = 0.0,
        min_v: float = -10.0,
        max_v: float = 10.0,
        terminal: str = "default",
        sample_rate_hz: float = 1000.0,
        stale_after_s: float = 0.05,
        samples_per_read: int | None = None,
    ) -> None:
        if (volts_per_deg is None) == (Nm_per_volt is None):
            raise InputError(
                "give exactly one of `volts_per_deg` (a potentiometer) and `Nm_per_volt` "
                f"(a torque cell), got {volts_per_deg!r} and {Nm_per_volt!r}"
            )
        gain = volts_per_deg if volts_per_deg is not None else Nm_per_volt
        if gain is None or not (math.isfinite(gain) and gain != 0):
            raise InputError(f"the gain must be finite and non-zero, got {gain!r}")
        if not (math.isfinite(offset_v) and math.isfinite(min_v) and math.isfinite(max_v) and min_v < max_v):
            raise InputError(f"need finite `offset_v` and `min_v` < `max_v`, got {offset_v!r}, {min_v!r}, {max_v!r}")
        if terminal not in _TERMINALS:
            raise InputError(f"`terminal` must be one of {', '.join(_TERMINALS)}, got {terminal!r}")
        super().__init__(
            f"{'potentiometer' if volts_per_deg is not None else 'torque cell'} on {channel}",
            sample_rate_hz,
            stale_after_s,
            samples_per_read,
        )
        self.channel = channel
        self.volts_per_deg = volts_per_deg
        self.Nm_per_volt = Nm_per_volt
        self.offset_v = float(offset_v)
        self.min_v, self.max_v = float(min_v), float(max_v)
        self.terminal = terminal
        self.quantity = "angle" if volts_per_deg is not None else "torque"

    def _configure(self, task: Any, nidaqmx: Any) -> None:
        c = nidaqmx.constants
        task.ai_channels.add_ai_voltage_chan(
            self.channel,
            terminal_config=c.TerminalConfiguration[self.terminal.upper()],
            min_val=self.min_v,
            max_val=self.max_v,
            units=c.VoltageUnits.VOLTS,
        )

    def _convert(self, raw: float) -> float:
        if self.volts_per_deg is not None:
            return volts_to_angle_rad(raw, self.volts_per_deg, self.offset_v)
        return volts_to_torque_Nm(raw, self.Nm_per_volt, self.offset_v)  # type: ignore[arg-type]
