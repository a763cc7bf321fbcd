"""``fesmpc stim-check``: stimulate at a constant current for a while and report what the device acknowledged.

What a lab runs to check the electrodes and the stimulator before a participant's session. Only the rig
file's ``[stimulator]`` table is needed. A current above the participant's (or the rig's) hard limit is
refused before anything is sent. On any device error or refused command the I/O thread sends the stop
command at once (and awaits its acknowledgement), and the check fails with the device's reason; a silent
device fails within 2 s.
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from typing import Any

from ..errors import InputError
from ..model import Participant
from .base import DeviceFault, StimulatorProtocol, quantise_current
from .factory import open_stimulator, settings_for
from .rigfile import RigFile
from .stimulator_io import StimulatorIO

__all__ = ["StimCheckResult", "stim_check"]


@contextlib.contextmanager
def _sigterm_raises() -> Iterator[None]:
    """SIGTERM raises KeyboardInterrupt while the check runs (main thread only), so it stops like Ctrl-C."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def _raise(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt("SIGTERM")

    old = signal.signal(signal.SIGTERM, _raise)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


@dataclass
class StimCheckResult:
    """What a stimulation check found.

    Attributes
    ----------
    ok : bool
        The device stimulated for the whole duration without a fault and acknowledged the stop.
    device : str
        The stimulator's name.
    requested_mA : float
        The current asked for [mA].
    sent_mA : float
        The current sent, in the device's steps (rounded down) [mA].
    stimulation_period_s : float
        The period the device runs at [s].
    updates_acknowledged : int
        Current commands the device acknowledged.
    keepalives : int
        Watchdog packets sent.
    stimulated_s : float
        How long it stimulated before the end or the fault [s].
    stop_acknowledged : bool
        Whether the stop command was acknowledged.
    fault : dict or None
        The fault that ended the check (``kind``, ``detail``, ``channel``), if any.
    """

    ok: bool
    device: str
    requested_mA: float
    sent_mA: float
    stimulation_period_s: float
    updates_acknowledged: int
    keepalives: int
    stimulated_s: float
    stop_acknowledged: bool
    fault: dict[str, Any] | None = field(default=None)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (``fesmpc stim-check --json``)."""
        return asdict(self)

    @property
    def message(self) -> str:
        """One line for the operator."""
        if self.fault is not None:
            return f"{self.device}: {self.fault['detail']}; stimulation stopped" + (
                "" if self.stop_acknowledged else " (the stop was not acknowledged: the device's watchdog stops it)"
            )
        if not self.stop_acknowledged:
            return f"{self.device}: stimulated {self.stimulated_s:.1f} s but the stop was not acknowledged"
        return (
            f"{self.device}: {self.sent_mA:g} mA for {self.stimulated_s:.1f} s, "
            f"{self.updates_acknowledged} command(s) acknowledged, period {self.stimulation_period_s * 1e3:.1f} ms,"
            " stop acknowledged"
        )


def stim_check(
    rig: RigFile,
    participant: Participant,
    current_mA: float,
    duration_s: float,
    *,
    protocol: StimulatorProtocol | None = None,
    start_timeout_s: float = 1.9,
    clock: Callable[[], float] = time.monotonic,
) -> StimCheckResult:
    """Stimulate at ``current_mA`` for ``duration_s`` and report what the device acknowledged.

    Parameters
    ----------
    rig : RigFile
        The rig (only ``[stimulator]`` is used).
    participant : Participant
        Whose hard current limit applies.
    current_mA : float
        The constant current [mA], in ``(0, limit]``.
    duration_s : float
        How long to stimulate [s], in ``(0, 600]``.
    protocol : StimulatorProtocol, optional
        The device's protocol object (default: the one the rig file names, on its port).
    start_timeout_s : float
        Longest wait for the device to initialise [s] (a silent device fails within this).
    clock : callable
        Monotonic time source [s].

    Raises
    ------
    InputError
        If the current is above the participant's or the rig's hard limit, or not positive, or the duration
        is out of range: before anything is sent to the device.
    DeviceFaultError
        If the device does not initialise (silent, refusing, unplugged).
    """
    limit = rig.current_limit_mA(participant.stimulation.I_max_mA)
    if not 0.0 < current_mA <= limit:
        raise InputError(
            f"`current_mA` must be in (0, {limit:g}] mA (the hard limit of participant "
            f"{participant.name} and this rig), got {current_mA:g}; nothing was sent"
        )
    if not 0.0 < duration_s <= 600.0:
        raise InputError(f"`duration_s` must be in (0, 600] s, got {duration_s:g}")
    if protocol is None:
        protocol = open_stimulator(rig)
    sent = quantise_current(current_mA, protocol.current_step_mA, limit)
    if sent <= 0.0:
        raise InputError(
            f"`current_mA` {current_mA:g} mA is below the {protocol.name}'s {protocol.current_step_mA:g} "
            "mA step: it would stimulate at 0 mA; nothing was sent"
        )
    io = StimulatorIO(protocol, settings_for(rig, participant), start_timeout_s=start_timeout_s, clock=clock)
    fault: DeviceFault | None = None
    stimulated = 0.0
    with _sigterm_raises():  # a `kill` of the check is a Ctrl-C: the stop is sent and awaited
        try:
            io.start()
            t0 = clock()
            io.set_currents(current_mA)
            while clock() - t0 < duration_s:
                if io.fault is not None:
                    fault = io.fault
                    break
                time.sleep(0.005)
            stimulated = clock() - t0
        finally:
            io.close()
    fault = fault or io.fault
    return StimCheckResult(
        ok=fault is None and io.stop_acknowledged,
        device=protocol.name,
        requested_mA=float(current_mA),
        sent_mA=sent,
        stimulation_period_s=io.period_s,
        updates_acknowledged=io.stats.updates,
        keepalives=io.stats.keepalives,
        stimulated_s=stimulated,
        stop_acknowledged=io.stop_acknowledged,
        fault=None if fault is None else {"kind": fault.kind, "detail": fault.detail, "channel": fault.channel},
    )
