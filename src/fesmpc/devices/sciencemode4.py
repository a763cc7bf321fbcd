"""Hasomed P24 (ScienceMode4) driver, built on the ``science-mode-4`` package (0.0.23).

:class:`P24` implements :class:`~fesmpc.devices.base.StimulatorProtocol` with the library's own serial
connection, packets and mid-level layer (``Ml_init``, ``Ml_update``, ``Ml_get_current_data``, ``Ml_stop``).
What it adds is what a session with a person in the chair needs and the library does not give:

* **a deadline on every call.** The library awaits each acknowledgement for up to 5 s, polling every 10 ms,
  and does not expose that timeout (``protocol/protocol_helper.py``, ``send_packet_and_wait``). Every call
  runs on a private event loop, in the calling thread, under ``asyncio.wait_for(..., ack_timeout_s)``; a
  silent device raises ``no_ack`` within about ``ack_timeout_s`` (0.1 s by default), not 5 s;
* **no hidden 3 s sleep-and-reopen.** On a serial error the library's connection closes the port, sleeps
  3 s, reopens it and writes the last packet again (``utils/serial_port_connection.py``, ``_read_intern``).
  The connection here is a subclass whose reads, writes and buffer clears raise instead (kind ``port``), and
  whose writes time out after ``ack_timeout_s``;
* **errors pulled, not pushed.** The P24 reports an electrode error, a pulse timeout or a low current only as
  a channel state in the answer to ``Ml_get_current_data``. :meth:`P24.keep_alive` pulls it; so does
  :meth:`P24.update` whenever the states are older than :attr:`P24.state_pull_s`, so a caller that sends an
  update every stimulation period (and so never needs a keep-alive) still sees the states that often. The
  library's ``get_current_data`` raises on the packet's overall result before the channel states can be read
  (``mid_level/mid_level_layer.py``); the packet is sent here through the layer's ``send_packet_and_wait``
  and both the overall result and the channel states are mapped to faults;
* **one thread.** The library clears its input buffer on every call, so two threads on one port would eat
  each other's acknowledgements. The first thread that talks to the device owns it (and the private event
  loop); a call from another thread raises :class:`~fesmpc.devices.base.DeviceError`. Do not call the methods
  from inside a running asyncio event loop.

Encoding (the library's): current in 0.5 mA steps (``2 * I + 300``), 0-130 mA here; each pulse point lasts
0-4095 us; the period is a whole number of milliseconds (so 33 Hz is sent as 30 ms, 33.3 Hz, and anything
above 666.7 Hz as 1 ms). The pulse sent is charge-balanced and biphasic: ``+I`` for ``pulse_width_us``, then
``-I`` for ``pulse_width_us``, no inter-phase gap, no device-side ramp.

The library logs every call at INFO level on its own stderr handler (``utils/logger.py``); an application
that does not want a line per keep-alive sets ``logging.getLogger("science_mode_4").setLevel(logging.WARNING)``.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections.abc import Awaitable, Callable
from typing import TypeVar

from science_mode_4 import (
    ChannelPoint,
    DeviceP24,
    MidLevelChannelConfiguration,
    ProtocolError,
    ResultAndError,
    StimStatus,
)
from science_mode_4.mid_level.mid_level_current_data import (
    PacketMidLevelGetCurrentData,
    PacketMidLevelGetCurrentDataAck,
)

from ..errors import InputError
from .base import DeviceError, DeviceFault, DeviceFaultError, StimulationSettings
from .sciencemode4_limits import LIMITS
from .sciencemode4_link import (
    _SERIAL_ERRORS,
    _BoundedSerialConnection,
    _PortFailure,
    _StrictPacketBuffer,
    sm4_frame_is_valid,
)

__all__ = ["P24", "sm4_frame_is_valid"]

_T = TypeVar("_T")

#: Channel states that :meth:`P24.keep_alive` maps to faults: state -> (fault kind, wording).
_CHANNEL_FAULTS: dict[ResultAndError, tuple[str, str]] = {
    ResultAndError.ELECTRODE_ERROR: ("electrode", "electrode error"),
    ResultAndError.PULSE_TIMEOUT_ERROR: ("pulse_timeout", "pulse timeout"),
    ResultAndError.PULSE_LOW_CURRENT_ERROR: ("low_current", "low current"),
}


def _is_step(value: float, step: float) -> bool:
    return abs(value / step - round(value / step)) < 1e-6


class P24:
    """Hasomed P24 on ScienceMode4 (mid level), on the ``science-mode-4`` package, with deadlines.

    Used from one thread only (the I/O thread): the first thread that calls a method owns the instance and a
    private asyncio event loop created in that thread; a call from another thread raises
    :class:`~fesmpc.devices.base.DeviceError` (only :meth:`close` is allowed from another thread, when no call
    is in progress). The instance creates no threads.

    Every method that talks to the device raises :class:`~fesmpc.devices.base.DeviceFaultError` on a fault:
    ``no_ack`` (no acknowledgement within ``ack_timeout_s``), ``error_ack`` (the device refused a command,
    or sent a general error or unknown-command packet), ``electrode``, ``pulse_timeout``, ``low_current``
    (channel states, see :meth:`keep_alive`), ``port`` (the serial port failed) or ``protocol`` (an answer
    the library could not decode).

    Parameters
    ----------
    port : str
        Serial port of the P24 (e.g. ``/dev/ttyACM0``, ``COM3``). Not opened until :meth:`initialise`.
    ack_timeout_s : float
        Deadline for each acknowledgement [s], in [0.01, 1] (the library's own 5 s is never reached); also
        the serial write timeout.
    device_stops_on_error : bool
        Passed to ``Ml_init`` as ``do_stop_on_all_errors``. False (default, as in the library's mid-level
        example, "to be able to see errors during get_current_data"): the device keeps stimulating and
        reports the channel state, this driver raises at the next state pull (within :attr:`state_pull_s`,
        or the caller's keep-alive interval if shorter) and the I/O thread stops. True: the device also stops
        by itself on any channel error, including a low-current state below the 15 mA this driver needs
        before it trusts that state.

    Attributes
    ----------
    port : str
        The serial port.
    ack_timeout_s : float
        Deadline for each acknowledgement [s].
    device_stops_on_error : bool
        What ``Ml_init`` was (or will be) given as ``do_stop_on_all_errors``.
    period_s : float
        Stimulation period in force after :meth:`initialise` [s] (NaN before).
    device_id : str or None
        The device's identifier, read in :meth:`initialise`.
    firmware_version : str or None
        The device's firmware version, read in :meth:`initialise`.
    """

    #: Device name for messages.
    name: str = "P24"
    #: What the device can do (:mod:`~fesmpc.devices.sciencemode4_limits`).
    limits = LIMITS
    #: Current resolution [mA].
    current_step_mA: float = LIMITS.current_step_mA
    #: The P24 stops by itself about this long after the last command [s].
    watchdog_s: float = 2.0
    #: Largest current this driver sends [mA] (the device's mid-level maximum).
    current_max_mA: float = LIMITS.current_max_mA
    #: Smallest commanded current at which a low-current channel state is trusted [mA]: the P24's
    #: electrode/current detection needs at least 15 mA, so below it the state is not a fault.
    detection_min_mA: float = 15.0
    #: Longest age of the channel states before :meth:`update` pulls them too [s].
    state_pull_s: float = 0.2

    def __init__(self, port: str, ack_timeout_s: float = 0.1, *, device_stops_on_error: bool = False) -> None:
        if not isinstance(port, str) or not port:
            raise InputError(f"`port` must be a non-empty serial port path, got {port!r}")
        if not (
            isinstance(ack_timeout_s, (int, float)) and math.isfinite(ack_timeout_s) and 0.01 <= ack_timeout_s <= 1.0
        ):
            raise InputError(f"`ack_timeout_s` must be in [0.01, 1] s for the P24, got {ack_timeout_s!r}")
        self.port = port
        self.ack_timeout_s = float(ack_timeout_s)
        self.device_stops_on_error = bool(device_stops_on_error)
        self.period_s = math.nan
        self.device_id: str | None = None
        self.firmware_version: str | None = None
        self._conn = _BoundedSerialConnection(port, self.ack_timeout_s)
        self._conn.last_write_s = math.nan
        self._device = DeviceP24(self._conn)
        # only fully checked frames become answers: the device and each of its layers (built with the library's
        # buffer in DeviceP24.__init__) read through the strict one (library internals: pinned to 0.0.23)
        strict = _StrictPacketBuffer(self._conn, self._device._packet_factory)
        self._device._packet_buffer = strict
        for layer in (self._device._layer_general, self._device._layer_mid_level, self._device._layer_low_level):
            layer._packet_buffer = strict
        self._mid = self._device.get_layer_mid_level()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._owner: int | None = None
        self._busy = False
        self._running = False
        self._indices: tuple[int, ...] = ()  # library channel indices (0-7) of the configured channels
        self._pulse_width_us = 0
        self._period_ms = 0
        self._limit_mA = 0.0
        self._commanded: tuple[float, ...] = ()
        self._last_pull = -math.inf

    def __repr__(self) -> str:
        return f"P24(port={self.port!r}, ack_timeout_s={self.ack_timeout_s!r})"

    # ------------------------------------------------------------------ StimulatorProtocol
    @property
    def last_write_s(self) -> float:
        """When the last frame's last byte was handed to the port (monotonic clock) [s]; NaN before any."""
        return float(self._conn.last_write_s)

    def initialise(self, settings: StimulationSettings) -> float:
        """Open the port, bring the device to mid level with zero current on the configured channels.

        The steps (each under the deadline): GetStimStatus, a low- or mid-level stop if the device is still
        initialised or running (as ``DeviceP24.initialize`` does), GetDeviceId, GetExtendedVersion,
        ``Ml_init``, ``Ml_update`` with 0 mA biphasic pulses on the configured channels.

        Parameters
        ----------
        settings : StimulationSettings
            ``channels`` distinct, in [1, 8] (the library's indices 0-7); ``pulse_width_us`` a whole number of
            microseconds per phase in [1, 4095] us, both phases within one period; ``frequency_hz`` in
            [0.5, 2000] Hz; ``current_limit_mA`` in (0, 130] mA.

        Returns
        -------
        float
            The stimulation period in force [s]: ``1 / frequency_hz`` rounded to the nearest whole
            millisecond, at least 1 ms.

        Raises
        ------
        InputError
            If a setting is outside the P24's range (nothing is sent).
        DeviceFaultError
            On a fault (see the class).
        """
        indices, width_us, period_ms, limit_mA = self._check_settings(settings)
        self._enter()
        try:
            self._running = False
            if not self._conn.is_open():
                self._open_port()
            status = self._call("GetStimStatus", self._device.get_layer_general().get_stim_status)
            if status.stim_status == StimStatus.LOW_LEVEL_INITIALIZED:
                self._call("Ll_stop", self._device.get_layer_low_level().stop)
            elif status.stim_status in (StimStatus.MID_LEVEL_INITIALIZED, StimStatus.MID_LEVEL_RUNNING):
                self._call("Ml_stop", self._mid.stop)
            self.device_id = self._call("GetDeviceId", self._device.get_layer_general().get_device_id)
            self.firmware_version = self._call(
                "GetExtendedVersion", self._device.get_layer_general().get_version
            ).firmware_version
            self._call("Ml_init", lambda: self._mid.init(self.device_stops_on_error))
            self._indices, self._pulse_width_us, self._period_ms, self._limit_mA = (
                indices,
                width_us,
                period_ms,
                limit_mA,
            )
            zero = tuple(0.0 for _ in indices)
            self._commanded = zero
            self._call("Ml_update", lambda: self._mid.update(self._configuration(zero)))
            self._last_pull = -math.inf
            self._running = True
            self.period_s = period_ms / 1000.0
            return self.period_s
        finally:
            self._leave()

    def update(self, currents_mA: tuple[float, ...]) -> None:
        """Send ``Ml_update`` with new currents; pull the channel states too if they are older than
        :attr:`state_pull_s`.

        Parameters
        ----------
        currents_mA : tuple of float
            Current per configured channel, in the order of ``settings.channels`` [mA]: each in
            [0, ``current_limit_mA``] and a multiple of 0.5 mA (already quantised and limited by the
            caller; anything else is refused, nothing is sent).

        Raises
        ------
        InputError
            If a current is out of range or not on a 0.5 mA step, or their number is wrong.
        DeviceError
            If the device is not initialised (or was stopped).
        DeviceFaultError
            On a fault, including a channel state pulled after the update (see :meth:`keep_alive`).
        """
        self._enter()
        try:
            self._require_running("update")
            values = self._check_currents(currents_mA)
            self._commanded = values  # before sending: if the answer is lost, assume it was applied
            self._call("Ml_update", lambda: self._mid.update(self._configuration(values)))
            if time.monotonic() - self._last_pull >= self.state_pull_s:
                self._pull_states()
        finally:
            self._leave()

    def keep_alive(self) -> None:
        """Send ``Ml_get_current_data`` (feeds the 2 s watchdog) and raise on a reported fault.

        Channel states of the configured channels: electrode error -> ``electrode`` ("electrode error on
        channel 2"), pulse timeout -> ``pulse_timeout``, low current -> ``low_current`` only when the
        current commanded on that channel is at least :attr:`detection_min_mA` (15 mA; the device cannot
        detect below it, so the state is ignored there); ok -> nothing. States of channels not configured
        are ignored. An overall result other than ok that no channel state explains is a fault too (of the
        channel-state kind, with no channel, or ``error_ack`` for any other result).

        Raises
        ------
        DeviceError
            If the device is not initialised (or was stopped).
        DeviceFaultError
            On a fault.
        """
        self._enter()
        try:
            self._require_running("keep_alive")
            self._pull_states()
        finally:
            self._leave()

    def poll(self) -> None:
        """Check that the port is still open and answers a status query (the P24 pushes nothing: its errors
        are pulled by :meth:`keep_alive`); no packet is sent and nothing waits.

        Raises
        ------
        DeviceFaultError
            ``port`` if the port failed while the device is initialised.
        """
        self._check_thread()
        if not self._running and not self._conn.is_open():
            return
        try:
            self._conn.check()
        except _PortFailure as err:
            raise self._fault("port", f"{self._where()}: {err}") from err

    def stop(self) -> None:
        """Send ``Ml_stop`` and wait for its acknowledgement (at most ``ack_timeout_s``).

        Commanding ends first: after a stop, :meth:`update` and :meth:`keep_alive` refuse until the next
        :meth:`initialise`.

        Raises
        ------
        DeviceFaultError
            ``no_ack`` if no acknowledgement came in time, ``error_ack`` if the device refused, ``port`` if the
            port is not open or failed (the stop could not be sent).
        """
        self._enter()
        try:
            self._running = False
            self._call("Ml_stop", self._mid.stop)
            self._commanded = tuple(0.0 for _ in self._indices)
        finally:
            self._leave()

    def close(self) -> None:
        """Close the port and the private event loop (idempotent; after :meth:`stop`)."""
        if self._busy and threading.get_ident() != self._owner:
            raise DeviceError(f"{self._where()}: close() from another thread while a call is in progress")
        self._running = False
        try:
            if self._conn.is_open():
                self._conn.close()
        except _SERIAL_ERRORS:
            pass  # closing a port that failed already
        if self._loop is not None:
            self._cancel_leftovers(self._loop)
            self._loop.close()
            self._loop = None
        self._owner = None

    # ------------------------------------------------------------------ checks
    def _check_settings(self, settings: StimulationSettings) -> tuple[tuple[int, ...], int, int, float]:
        LIMITS.check(settings)  # the rig file's check: nothing is sent for a setting the P24 cannot do
        width_us = round(settings.pulse_width_us)
        period_ms = max(1, math.floor(1000.0 / settings.frequency_hz + 0.5))
        return tuple(c - 1 for c in settings.channels), width_us, period_ms, float(settings.current_limit_mA)

    def _check_currents(self, currents_mA: tuple[float, ...]) -> tuple[float, ...]:
        values = tuple(currents_mA)
        channels = tuple(i + 1 for i in self._indices)
        if len(values) != len(channels):
            raise InputError(
                f"`currents_mA` must have one current per channel ({len(channels)} for channels "
                f"{channels}), got {len(values)}"
            )
        for pos, value in enumerate(values):
            if not (
                isinstance(value, (int, float))
                and math.isfinite(value)
                and 0.0 <= value <= self._limit_mA
                and _is_step(value, self.current_step_mA)
            ):
                raise InputError(
                    f"`currents_mA[{pos}]` (channel {channels[pos]}) must be in [0, "
                    f"{self._limit_mA:g}] mA (the current limit) in {self.current_step_mA:g} mA "
                    f"steps, got {value!r}"
                )
        return tuple(round(float(v) / self.current_step_mA) * self.current_step_mA for v in values)

    # ------------------------------------------------------------------ device I/O
    def _configuration(self, currents_mA: tuple[float, ...]) -> list[MidLevelChannelConfiguration | None]:
        """The library's per-channel list (index = library channel; None = not used)."""
        config: list[MidLevelChannelConfiguration | None] = [None] * 8
        for index, current in zip(self._indices, currents_mA):
            config[index] = MidLevelChannelConfiguration(
                is_active=True,
                ramp=0,
                period_in_ms=self._period_ms,
                points=[ChannelPoint(self._pulse_width_us, current), ChannelPoint(self._pulse_width_us, -current)],
            )
        return config

    def _pull_states(self) -> None:
        ack = self._call("Ml_get_current_data", lambda: self._mid.send_packet_and_wait(PacketMidLevelGetCurrentData()))
        self._last_pull = time.monotonic()
        if not isinstance(ack, PacketMidLevelGetCurrentDataAck):
            raise self._fault(
                "protocol", f"{self._where()}: Ml_get_current_data was answered with {type(ack).__name__}"
            )
        for index, commanded in zip(self._indices, self._commanded):
            state = ack.channel_error[index]
            if state not in _CHANNEL_FAULTS:
                continue
            kind, words = _CHANNEL_FAULTS[state]
            if kind == "low_current" and commanded < self.detection_min_mA:
                continue  # below the detection threshold: not trusted, not a fault
            extra = f" (commanded {commanded:g} mA)" if kind == "low_current" else ""
            raise self._fault(kind, f"{self._where()}: {words} on channel {index + 1}{extra}", channel=index + 1)
        result = ack.result_error
        if result == ResultAndError.NO_ERROR:
            return
        if result in _CHANNEL_FAULTS and result in ack.channel_error:
            return  # the overall result repeats a channel state ignored above
        kind = _CHANNEL_FAULTS[result][0] if result in _CHANNEL_FAULTS else "error_ack"
        raise self._fault(
            kind, f"{self._where()}: Ml_get_current_data answered {result.name} (no channel state explains it)"
        )

    def _open_port(self) -> None:
        try:
            self._conn.open()
        except _PortFailure as err:
            raise self._fault("port", f"{self._where()}: could not open the port: {err}") from err

    def _call(self, what: str, make: Callable[[], Awaitable[_T]]) -> _T:
        """Run one library coroutine on the private loop under the deadline, mapping every failure."""
        if not self._conn.is_open():
            raise self._fault("port", f"{self._where()}: the port is not open ({what} not sent)")
        loop = self._loop
        assert loop is not None  # created by _enter
        self._cancel_leftovers(loop)
        try:
            return loop.run_until_complete(asyncio.wait_for(make(), self.ack_timeout_s))
        except TimeoutError as err:  # asyncio.TimeoutError is TimeoutError since 3.11
            raise self._fault(
                "no_ack", f"{self._where()} did not answer {what} within {self.ack_timeout_s * 1000:.0f} ms"
            ) from err
        except _PortFailure as err:
            raise self._fault("port", f"{self._where()}: {what}: {err}") from err
        except ProtocolError as err:
            text = str(err)
            if text.startswith("No valid answer"):  # the library's own 5 s timeout (unreachable here)
                raise self._fault("no_ack", f"{self._where()} did not answer {what}: {text}") from err
            raise self._fault("error_ack", f"{self._where()} refused {what}: {text}") from err
        except (ValueError, KeyError, IndexError) as err:  # an answer the library could not decode
            raise self._fault(
                "protocol", f"{self._where()}: undecodable answer to {what}: {type(err).__name__}: {err}"
            ) from err
        finally:
            self._cancel_leftovers(loop)

    @staticmethod
    def _cancel_leftovers(loop: asyncio.AbstractEventLoop) -> None:
        """Cancel tasks a previous call left behind (e.g. interrupted by Ctrl-C), so none of them reads the
        port during the next call."""
        if loop.is_closed() or loop.is_running():
            return
        tasks = [t for t in asyncio.all_tasks(loop) if not t.done()]
        for task in tasks:
            task.cancel()
        if tasks:  # each is waiting in a 10 ms sleep: the cancellation is immediate
            loop.run_until_complete(asyncio.gather(*tasks, return_exceptions=True))

    # ------------------------------------------------------------------ thread ownership
    def _check_thread(self) -> None:
        me = threading.get_ident()
        if self._owner is not None and self._owner != me:
            raise DeviceError(
                f"{self._where()} is owned by thread {self._owner}; called from thread {me} "
                f"(one thread must own the port)"
            )

    def _enter(self) -> None:
        self._check_thread()
        try:
            asyncio.get_running_loop()
        except RuntimeError:
            pass
        else:
            raise DeviceError(
                f"{self._where()}: called from inside a running asyncio event loop; call it from "
                f"a plain thread (it runs the library on its own loop)"
            )
        if self._loop is None:
            self._loop = asyncio.new_event_loop()
            self._owner = threading.get_ident()
        self._busy = True

    def _leave(self) -> None:
        self._busy = False

    def _require_running(self, what: str) -> None:
        if not self._running:
            raise DeviceError(f"{self._where()}: {what}() before initialise() (or after stop())")

    def _where(self) -> str:
        return f"P24 on {self.port}"

    def _fault(self, kind: str, detail: str, channel: int | None = None) -> DeviceFaultError:
        return DeviceFaultError(DeviceFault(kind, detail, channel=channel, t_s=time.monotonic()))
