"""A hardware rig: one stimulator and one or two sensors composed into the session loop's :class:`Rig`.

The loop, estimator, controllers, supervisor and crash-safe log run unchanged. The host's clock paces the
loop at 100 Hz (the stimulator has no clock to offer); the stimulator's own period, set by its pulse
frequency, is recorded next to the control period in the session's metadata. A fault of the stimulator
(reported by its I/O thread) ends the session at the next read or write, within one control period, as a
:class:`~fesmpc.runtime.safety.RigFault` event; the I/O thread has already sent the stop command.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..devices.base import Sensor
from ..devices.factory import open_sensor, open_stimulator, settings_for
from ..devices.rigfile import RigFile
from ..devices.stimulator_io import StimulatorIO
from ..model import Participant, Stimulation
from ..plant import Reading
from ..priority import RealtimeGrant, request_realtime
from .rig import RigBase
from .safety import RigFault

__all__ = ["HardwareRig", "open_hardware_rig"]


@dataclass
class _Priority:
    """Real-time settings handed to the I/O thread (it asks for them itself, first thing)."""

    fifo_priority: int
    cpu: int | None
    grants: list[RealtimeGrant]

    def __call__(self) -> None:
        self.grants.append(request_realtime(fifo_priority=self.fifo_priority, cpu=self.cpu))


class HardwareRig(RigBase):
    """A stimulator (through its I/O thread) and sensors as a :class:`~fesmpc.runtime.rig.Rig`.

    Parameters
    ----------
    stimulator : StimulatorIO
        The stimulator's I/O thread (not started yet: :meth:`start` starts it).
    angle : Sensor
        The knee-angle sensor [rad].
    stimulation : Stimulation
        The participant's stimulation settings (its current conversion sets :attr:`u_max` from the hard
        limit; the loop sends the current itself).
    torque : Sensor, optional
        A torque sensor [N m].
    clock : callable
        Monotonic time source [s].
    """

    def __init__(
        self,
        stimulator: StimulatorIO,
        angle: Sensor,
        stimulation: Stimulation,
        *,
        torque: Sensor | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__()
        self.stimulator, self.angle, self.torque, self.stimulation = stimulator, angle, torque, stimulation
        self._clock = clock
        self._t0 = math.nan
        self.stimulating = False
        self._started = False
        self._closed = False
        self._stop_reported = False
        self._fault_raised = False
        #: Largest normalised stimulation the rig's hard limit allows [-].
        self.u_max = stimulation.u_for_current(stimulator.settings.current_limit_mA)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Start the sensors, then initialise the stimulator (zero current); everything is closed again if
        any part fails."""
        try:
            self.angle.start()
            if self.torque is not None:
                self.torque.start()
            self.stimulator.start()
        except BaseException:
            self.close()
            raise
        self._t0 = self._clock()
        self._started = True

    def __enter__(self) -> HardwareRig:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the stimulator (stop command, acknowledgement awaited), close its port, close the sensors."""
        if self._closed:
            return
        self._closed = True
        try:
            self._stop_and_report()
        finally:
            for sensor in (self.angle, self.torque):
                if sensor is not None:
                    try:
                        sensor.close()
                    except Exception as err:  # noqa: BLE001 - safety: the stimulator was stopped first; a sensor that fails to close must not keep the others open (logged)
                        self.events.append({"kind": "sensor_close", "detail": f"{type(err).__name__}: {err}"})

    # ------------------------------------------------------------------ the Rig interface
    def read(self) -> Reading:
        """The newest angle (and torque) sample; raises :class:`RigFault` if the stimulator failed."""
        self._check()
        a = self.angle.read()
        torque = math.nan
        if self.torque is not None:
            s = self.torque.read()
            torque = s.value if s.fresh else math.nan
        self.events.extend(self.angle.drain_events())
        if self.torque is not None:
            self.events.extend(self.torque.drain_events())
        t = a.t_host_s - self._t0 if math.isfinite(a.t_host_s) else self._clock() - self._t0
        return Reading(t, a.value if a.fresh else math.nan, torque, a.seq, a.fresh)

    def write(self, u: float, current_mA: float, *, motor_Nm: float = 0.0) -> None:
        """Hand the stimulation for the next period to the I/O thread (returns at once).

        Parameters
        ----------
        u : float
            Normalised stimulation [-] (the supervisor's output, in [0, u_max]).
        current_mA : float
            The current it stands for [mA] (quantised by the I/O thread as the device does, never above the
            hard limit).
        motor_Nm : float
            A knee motor's torque [N m]: this rig has none, so only 0 (anything else is refused).
        """
        self.no_motor(motor_Nm)
        self._check()
        sent = self.stimulator.set_currents(current_mA if u > 0.0 else 0.0)
        self.stimulating = any(c > 0.0 for c in sent)

    def delivered_mA(self) -> float:
        """The current the stimulator last acknowledged [mA] (the largest of its channels): rounded down to
        the device's step, and a command superseded before the I/O thread sent it never counts."""
        return max(self.stimulator.sent, default=0.0)

    def pause(self) -> None:
        """Between phases: zero current at once and wait for the device to acknowledge it, instead of the stop
        that ends the rig; if the zero is not acknowledged, the rig is stopped and closed (and the next phase
        faults at its first read)."""
        io = self.stimulator
        io.stop_now()
        self.stimulating = False
        if not io.wait_off():
            self.events.append(
                {"kind": "stop_not_acknowledged", "detail": "zero current after a phase not acknowledged: rig stopped"}
            )
            self.close()

    def stop_stimulation(self) -> None:
        """Stimulation off: the stop command, acknowledgement awaited (the session is over)."""
        self.stimulating = False
        self._stop_and_report()

    def metadata(self) -> dict[str, Any]:
        """What the session log records about the rig: devices, the stimulator's own period, I/O statistics."""
        io = self.stimulator
        return {
            "stimulator": io.protocol.name,
            "channels": list(io.settings.channels),
            "pulse_width_us": io.settings.pulse_width_us,
            "frequency_hz": io.settings.frequency_hz,
            "stimulation_period_s": io.period_s,
            "current_limit_mA": io.settings.current_limit_mA,
            "current_step_mA": io.protocol.current_step_mA,
            "angle_sensor": type(self.angle).__name__,
            "torque_sensor": type(self.torque).__name__ if self.torque is not None else None,
        }

    def io_summary(self) -> dict[str, Any]:
        """What the stimulator's I/O thread did: updates, keep-alives, commands superseded (latest wins), the
        longest gap between packets [s], and from the controller's decision to the command's last byte written
        on the port and to its acknowledgement (median, p99) [us]."""
        st = self.stimulator.stats

        def q(values: list[float]) -> dict[str, float | None]:
            a = np.asarray([v for v in values if math.isfinite(v)]) * 1e6
            return {
                "median_us": float(np.median(a)) if a.size else None,
                "p99_us": float(np.percentile(a, 99)) if a.size else None,
            }

        return {
            "updates": st.updates,
            "keepalives": st.keepalives,
            "superseded": st.superseded,
            "max_gap_s": st.max_gap_s,
            "decision_to_written": q(st.write_latency_s),
            "decision_to_acknowledged": q(st.update_latency_s),
        }

    # ------------------------------------------------------------------ internals
    def _check(self) -> None:
        fault = self.stimulator.fault
        if fault is not None:
            self._fault_raised = True
            raise RigFault(f"device_{fault.kind}", fault.detail)
        if self._started and not self.stimulator.running:
            raise RigFault("device_port", f"{self.stimulator.protocol.name}: the I/O thread stopped")

    def _stop_and_report(self) -> None:
        io = self.stimulator
        io.close()  # the stop was sent by the I/O thread (at once after a fault, or now); idempotent
        if self._stop_reported or not io.started:
            return
        self._stop_reported = True
        fault = io.fault
        if fault is not None and not self._fault_raised:  # after the last sample (or while stopping): log it too
            self.events.append({"kind": f"device_{fault.kind}", "detail": fault.detail + " (after the last sample)"})
        if not io.stop_acknowledged:
            self.events.append(
                {
                    "kind": "stop_not_acknowledged",
                    "detail": f"{io.protocol.name}: the stop command was not acknowledged "
                    f"({io.stop_error}); the device's own watchdog stops it",
                }
            )
        else:
            self.events.append(
                {"kind": "stimulator_stopped", "detail": f"{io.protocol.name}: stop command acknowledged"}
            )


def open_hardware_rig(
    rig: RigFile,
    participant: Participant,
    *,
    realtime_priority: bool | None = None,
    grants: list[RealtimeGrant] | None = None,
) -> HardwareRig:
    """Build (not start) the hardware rig a rig file describes, for a participant.

    Parameters
    ----------
    rig : RigFile
        The validated rig file (needs ``[angle]``).
    participant : Participant
        Whose current conversion and hard limit apply.
    realtime_priority : bool, optional
        Run the stimulator's I/O thread under ``SCHED_FIFO`` (one above the loop's priority); None: the rig
        file's ``[realtime] priority``.
    grants : list of RealtimeGrant, optional
        Receives what the I/O thread was granted (for the log's metadata).
    """
    angle_section = rig.require_angle()
    rt = rig.realtime
    wanted = rt.priority if realtime_priority is None else realtime_priority
    hook = _Priority(min(99, rt.fifo_priority + 1), rt.cpu, grants if grants is not None else []) if wanted else None
    io = StimulatorIO(open_stimulator(rig), settings_for(rig, participant), on_thread_start=hook)
    on_encoder = rig.torque if rig.torque is not None and rig.torque.device == "serial-encoder" else None
    angle = open_sensor(angle_section, "angle", encoder_torque=on_encoder)
    torque = open_sensor(rig.torque, "torque", angle_sensor=angle) if rig.torque is not None else None
    return HardwareRig(io, angle, participant.stimulation, torque=torque)
