"""The stimulator's serial I/O thread: the control loop never waits for a device.

The loop calls :meth:`StimulatorIO.set_currents` (it returns at once: the latest command wins). The thread

* sends a command only when it differs from what the device has, and at most once per stimulation period
  (an update sent faster than the pulse rate would be overwritten before the device applied it);
* feeds the device's watchdog at least every ``keepalive_s`` (0.2 s by default, far inside RehaStim 2's
  1.2 s and P24's 2 s), which on the P24 also pulls the channel states (errors are pulled there);
* polls for packets the device sends unasked (RehaStim 2's StimulationError) every ``poll_s``;
* on any fault (an error acknowledgement, a missing acknowledgement, a device error, a port error) records a
  :class:`~fesmpc.devices.base.DeviceFault`, sends the stop command at once, and stops commanding: the loop
  sees :attr:`StimulatorIO.fault` at its next read or write and ends the session;
* on :meth:`StimulatorIO.close` (every way out: normal end, error, Ctrl-C, SIGTERM) sends the stop command,
  waits for its acknowledgement (bounded by the protocol's deadline) and closes the port; whether the stop
  was acknowledged is :attr:`StimulatorIO.stop_acknowledged`.

Currents are quantised as the device does (rounded down to its step, never up) and never exceed the
settings' hard limit.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from ..errors import InputError
from .base import DeviceError, DeviceFault, DeviceFaultError, StimulationSettings, StimulatorProtocol, quantise_current

__all__ = ["StimulatorIO", "IOStats"]


@dataclass
class IOStats:
    """What the I/O thread did.

    Attributes
    ----------
    updates : int
        Current updates sent.
    keepalives : int
        Watchdog packets sent.
    superseded : int
        Commands replaced by a newer one before they were sent (latest wins).
    max_gap_s : float
        Longest time between two packets sent while the session ran [s].
    update_latency_s : list of float
        For each update sent: from the :meth:`StimulatorIO.set_currents` call that requested it to the
        device's acknowledgement [s].
    write_latency_s : list of float
        For each update sent: from that call (the controller's decision) to the command's last byte written
        on the port [s].
    """

    updates: int = 0
    keepalives: int = 0
    superseded: int = 0
    max_gap_s: float = 0.0
    update_latency_s: list[float] = field(default_factory=list)
    write_latency_s: list[float] = field(default_factory=list)


class StimulatorIO:
    """Owns a stimulator's port from one thread; the control loop hands it currents without waiting.

    Parameters
    ----------
    protocol : StimulatorProtocol
        The device's command set on its open port (used from this object's thread only).
    settings : StimulationSettings
        Channels, pulse width, frequency and the hard current limit.
    keepalive_s : float
        Longest time between two packets to the device [s] (at most 0.5; at most a third of the device's
        watchdog).
    poll_s : float
        How often the thread looks for packets the device sends unasked [s].
    start_timeout_s : float
        Longest wait for the device to initialise in :meth:`start` [s].
    on_thread_start : callable, optional
        Called first thing in the I/O thread (e.g. to give it real-time priority); its exceptions are
        reported by :meth:`start`.
    clock : callable
        Monotonic time source [s].
    """

    def __init__(
        self,
        protocol: StimulatorProtocol,
        settings: StimulationSettings,
        *,
        keepalive_s: float = 0.2,
        poll_s: float = 0.002,
        start_timeout_s: float = 3.0,
        on_thread_start: Callable[[], object] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not 0.0 < keepalive_s <= min(0.5, protocol.watchdog_s / 3):
            raise InputError(
                f"`keepalive_s` must be in (0, {min(0.5, protocol.watchdog_s / 3):g}] s for "
                f"{protocol.name} (watchdog {protocol.watchdog_s:g} s), got {keepalive_s!r}"
            )
        if not 0.0 < poll_s <= 0.01:
            raise InputError(f"`poll_s` must be in (0, 0.01] s (one control period), got {poll_s!r}")
        self.protocol = protocol
        self.settings = settings
        self.keepalive_s = float(keepalive_s)
        self.poll_s = float(poll_s)
        self.start_timeout_s = float(start_timeout_s)
        self._on_thread_start = on_thread_start
        self._clock = clock
        self._cv = threading.Condition()
        self._wanted: tuple[float, ...] = tuple(0.0 for _ in settings.channels)
        self._wanted_at = math.nan
        self._pending = False
        self._closing = False
        self._ready = threading.Event()
        self._done = threading.Event()
        self._start_error: BaseException | None = None
        self._thread: threading.Thread | None = None
        self.fault: DeviceFault | None = None
        self.period_s = math.nan
        self.sent: tuple[float, ...] = self._wanted
        self._inflight: tuple[float, ...] = self._wanted  # what the device has, or is being sent (under the lock)
        self.stop_acknowledged = False
        self.stop_error: str | None = None
        self.stats = IOStats()

    # ------------------------------------------------------------------ the loop's side (never blocks)
    def start(self) -> float:
        """Start the thread, initialise the device (zero current) and return the stimulation period [s].

        Raises
        ------
        DeviceFaultError
            If the device does not initialise (silent, refusing, or a port error); the port is closed.
        """
        if self._thread is not None:
            raise RuntimeError("StimulatorIO.start() called twice")
        # not a daemon: the interpreter waits for it, so the stop on the way out is always written (every call
        # in it has a deadline, so it always ends)
        self._thread = threading.Thread(target=self._run, name=f"fesmpc-{self.protocol.name}-io", daemon=False)
        self._thread.start()
        if not self._ready.wait(self.start_timeout_s):
            self.close()
            raise DeviceFaultError(
                DeviceFault(
                    "no_ack",
                    f"{self.protocol.name} did not initialise within {self.start_timeout_s:g} s",
                    t_s=self._clock(),
                )
            )
        if self._start_error is not None:
            self.close()
            err = self._start_error
            if isinstance(err, DeviceError):
                raise err
            raise DeviceError(f"{self.protocol.name}: initialisation failed: {type(err).__name__}: {err}") from err
        return self.period_s

    def set_currents(self, currents_mA: tuple[float, ...] | float) -> tuple[float, ...]:
        """Hand over the latest command (returns at once) and return what will be sent (quantised, limited).

        Parameters
        ----------
        currents_mA : float or tuple of float
            Current per configured channel [mA] (a single value: the same on every channel); NaN or <= 0 is
            off.
        """
        values = (
            (currents_mA,) * len(self.settings.channels)
            if isinstance(currents_mA, (int, float))
            else tuple(currents_mA)
        )
        if len(values) != len(self.settings.channels):
            raise InputError(
                f"expected {len(self.settings.channels)} currents (one per channel "
                f"{self.settings.channels}), got {len(values)}"
            )
        q = tuple(
            quantise_current(float(v), self.protocol.current_step_mA, self.settings.current_limit_mA) for v in values
        )
        with self._cv:
            if q != self._wanted:
                if self._pending:
                    self.stats.superseded += 1
                # against what the device has or is being sent (the update in flight), never the last one
                # acknowledged: a change back while an update is in flight must still be sent
                self._wanted, self._wanted_at, self._pending = q, self._clock(), q != self._inflight
                self._cv.notify()
        return q

    def stop_now(self) -> None:
        """Zero current at once (the next thing the thread sends), without closing."""
        self.set_currents(0.0)

    def wait_off(self, timeout_s: float | None = None) -> bool:
        """After :meth:`stop_now`: wait until the device has acknowledged zero current on every channel.

        Returns False if it did not within ``timeout_s`` (default: from the protocol's acknowledgement deadline,
        as :meth:`close`), or the thread failed or stopped; the caller then closes (the stop command).

        Parameters
        ----------
        timeout_s : float, optional
            Longest wait [s].
        """
        ack = float(self.protocol.ack_timeout_s)
        deadline = time.monotonic() + (timeout_s if timeout_s is not None else max(1.0, 6 * ack + 0.5))
        while time.monotonic() < deadline:
            if not self.running:
                return False
            with self._cv:
                if not self._pending and all(c == 0.0 for c in self._wanted) and all(c == 0.0 for c in self.sent):
                    return True
            time.sleep(self.poll_s / 4)
        return False

    def close(self, timeout_s: float | None = None) -> None:
        """Stop stimulation (stop command, acknowledgement awaited), close the port and end the thread.

        A Ctrl-C while the stop is under way does not cut it short (it is bounded by the protocol's deadlines);
        it is raised again once the thread has finished.

        Parameters
        ----------
        timeout_s : float, optional
            Longest wait for the thread to finish [s]; default: from the protocol's acknowledgement deadline
            (an update in flight and two stop attempts, with margin).
        """
        with self._cv:
            self._closing = True
            self._cv.notify()
        thread = self._thread
        if thread is None:  # never started: still make sure the port is closed
            self._safe_close()
            return
        if thread is threading.current_thread():
            return
        ack = float(self.protocol.ack_timeout_s)
        deadline = time.monotonic() + (timeout_s if timeout_s is not None else max(1.0, 6 * ack + 0.5))
        interrupted = False
        while thread.is_alive():
            left = deadline - time.monotonic()
            if left <= 0:
                break
            try:
                thread.join(left)
            except KeyboardInterrupt:
                interrupted = True
        if interrupted:
            raise KeyboardInterrupt

    @property
    def started(self) -> bool:
        """Whether the device was initialised (so a stop was, or will be, sent on the way out)."""
        return self._ready.is_set() and self._start_error is None

    @property
    def running(self) -> bool:
        """Whether the thread is commanding the device (started, no fault, not closed)."""
        return self._ready.is_set() and self.fault is None and not self._done.is_set()

    # ------------------------------------------------------------------ the thread
    def _run(self) -> None:
        try:
            if self._on_thread_start is not None:
                self._on_thread_start()
            self.period_s = float(self.protocol.initialise(self.settings))
        except BaseException as err:  # noqa: BLE001 - safety: any failure to initialise is reported to start() and the stop is sent, never lost
            self._start_error = err
            self._safe_stop()
            self._safe_close()
            self._done.set()
            self._ready.set()
            return
        last_packet = last_update = self._clock()
        self._ready.set()
        try:
            while True:
                with self._cv:
                    if self._closing:
                        break
                    now = self._clock()
                    waits = [self.poll_s, last_packet + self.keepalive_s - now]
                    if self._pending:
                        waits.append(last_update + self.period_s - now)
                    wait = min(waits)
                    if wait > 0:
                        self._cv.wait(wait)
                    if self._closing:
                        break
                    now = self._clock()
                    send = self._pending and now - last_update >= self.period_s
                    wanted, wanted_at = self._wanted, self._wanted_at
                    if send:
                        self._pending = False
                        self._inflight = wanted
                self.protocol.poll()
                if send:
                    self.protocol.update(wanted)
                    done = self._clock()
                    self.sent = wanted
                    self.stats.updates += 1
                    self.stats.update_latency_s.append(done - wanted_at)
                    self.stats.write_latency_s.append(self.protocol.last_write_s - wanted_at)
                    self.stats.max_gap_s = max(self.stats.max_gap_s, now - last_packet)
                    last_update = last_packet = done
                elif self._clock() - last_packet >= self.keepalive_s:
                    now = self._clock()
                    self.protocol.keep_alive()
                    self.stats.keepalives += 1
                    self.stats.max_gap_s = max(self.stats.max_gap_s, now - last_packet)
                    last_packet = self._clock()
        except DeviceFaultError as err:
            self.fault = err.fault
        except BaseException as err:  # noqa: BLE001 - safety: any failure of the I/O thread is a device fault, the stop follows
            kind = "port" if isinstance(err, OSError) else "protocol"  # unplugged, or the driver refused / broke
            self.fault = DeviceFault(
                kind, f"{self.protocol.name}: I/O thread failed: {type(err).__name__}: {err}", t_s=self._clock()
            )
        finally:
            self.stop_acknowledged = self._safe_stop()
            self._safe_close()
            self._done.set()

    def _safe_stop(self) -> bool:
        try:
            self.protocol.stop()
        except BaseException as err:  # noqa: BLE001 - safety: the stop is tried on every way out; its failure is reported
            if self.fault is None and not self._closing:
                self.fault = DeviceFault(
                    "no_ack", f"{self.protocol.name}: stop not acknowledged: {err}", t_s=self._clock()
                )
            self.stop_error = f"{type(err).__name__}: {err}"
            return False
        self.sent = tuple(0.0 for _ in self.settings.channels)
        with self._cv:
            self._inflight = self.sent
        return True

    def _safe_close(self) -> None:
        try:
            self.protocol.close()
        except Exception:  # noqa: BLE001 - safety: after the stop, closing a port that failed already must not hide the fault
            pass
