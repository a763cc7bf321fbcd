"""The rig a session runs on: chosen once into a typed value, opened with one context manager.

A session's ``rig`` option is parsed once by :func:`parse_rig` into a :data:`RigChoice`: the in-process
:class:`SimulatedLegChoice`, a network rig (:class:`UdpRigChoice`, ``udp://HOST:PORT``) or the stimulator and
sensors of a rig file (:class:`RigFileChoice`, validated when parsed). :func:`open_rig` opens any of them and
yields an :class:`OpenRig`: the rig, the simulated leg where there is one, how the loop is paced, and what the
session's metadata records about the rig; it closes everything on every way out.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from ..devices.rigfile import RigFile, load_rig_file
from ..errors import InputError
from ..priority import RealtimeGrant
from .wire import parse_rig_url

if TYPE_CHECKING:  # not loaded with the rig choice: a command line that only checks it stays light
    from ..model import Participant
    from ..plant import SimulatedLeg
    from .rig import Rig, SimulatedRig

__all__ = [
    "SimulatedLegChoice",
    "UdpRigChoice",
    "RigFileChoice",
    "RigChoice",
    "parse_rig",
    "OpenRig",
    "open_rig",
]


@dataclass(frozen=True)
class SimulatedLegChoice:
    """The in-process simulated leg (the trial's own plant)."""

    def __str__(self) -> str:
        return "in-process simulated leg"


@dataclass(frozen=True)
class UdpRigChoice:
    """A network rig (e.g. ``fesmpc rig-sim``) speaking the UDP rig protocol.

    Attributes
    ----------
    url : str
        ``udp://HOST:PORT``.
    host : str
        Its host.
    port : int
        Its port, in [1, 65535].
    """

    url: str
    host: str
    port: int

    def __str__(self) -> str:
        return self.url


@dataclass(frozen=True)
class RigFileChoice:
    """The stimulator and sensors of a rig file.

    Attributes
    ----------
    path : str
        The file.
    file : RigFile
        Its validated contents (a session needs its ``[angle]`` table: checked when parsed).
    """

    path: str
    file: RigFile

    def __str__(self) -> str:
        return self.path


#: Where a session runs.
RigChoice = SimulatedLegChoice | UdpRigChoice | RigFileChoice


def parse_rig(value: str | None) -> RigChoice:
    """The rig named by a session's ``rig`` option, checked before anything is opened.

    Parameters
    ----------
    value : str or None
        None: the in-process simulated leg; ``udp://HOST:PORT``: a network rig; anything else: the path of a
        rig file, read and validated here (with its ``[angle]`` table).
    """
    if value is None:
        return SimulatedLegChoice()
    if value.startswith("udp://"):
        host, port = parse_rig_url(value)
        return UdpRigChoice(value, host, port)
    rig_file = load_rig_file(value)
    rig_file.require_angle()
    return RigFileChoice(value, rig_file)


@dataclass
class OpenRig:
    """An opened rig, as :func:`open_rig` yields it.

    Attributes
    ----------
    rig : Rig
        What the session loop reads and writes.
    leg : SimulatedLeg or None
        The in-process leg (to lock the arm for an isometric test, to read its clock); None on a rig.
    realtime : bool
        The loop is paced in real time.
    sync_to_rig : bool
        The rig paces the loop (a network rig streams one sample per period).
    metadata : dict
        What the session's metadata records about the rig (a hardware rig's devices and stimulation period).
    grants : list of RealtimeGrant
        What the rig's own threads were granted of real-time scheduling (a stimulator's I/O thread).
    summary : callable or None
        After the session: what the rig's I/O did (a hardware rig's
        :meth:`~fesmpc.runtime.hardware.HardwareRig.io_summary`).
    """

    rig: Rig
    leg: SimulatedLeg | None
    realtime: bool
    sync_to_rig: bool
    metadata: dict[str, Any] = field(default_factory=dict)
    grants: list[RealtimeGrant] = field(default_factory=list)
    summary: Callable[[], dict[str, Any]] | None = None


@contextmanager
def open_rig(
    choice: RigChoice,
    participant: Participant,
    *,
    dt: float,
    simulated: Callable[[], SimulatedRig],
    realtime: bool = False,
    realtime_priority: bool = False,
    spin_ms: float = 0.8,
    motor: bool = False,
) -> Iterator[OpenRig]:
    """Open the rig of ``choice`` for ``participant``; it is closed (stimulation off) on every way out.

    Parameters
    ----------
    choice : RigChoice
        Where the session runs (from :func:`parse_rig`).
    participant : Participant
        Whose current conversion and hard limit the rig applies (a network rig must be set up for the same
        participant: checked against its name).
    dt : float
        The control period [s].
    simulated : callable
        Builds the in-process rig (the trial's leg) when ``choice`` is the simulated leg.
    realtime : bool
        Pace the simulated leg in real time (a network or hardware rig always is).
    realtime_priority : bool
        Run a hardware rig's I/O thread under ``SCHED_FIFO`` (also when its rig file's ``[realtime]`` asks).
    spin_ms : float
        A network rig's read polls instead of sleeping for up to this long after each sample is due [ms].
    motor : bool
        The session drives the knee motor: a network rig must have one (protocol version 2). A hardware rig
        has none yet: the trial refuses a protocol with the motor on a rig file before opening anything.
    """
    if isinstance(choice, SimulatedLegChoice):
        sim = simulated()
        yield OpenRig(sim, sim.leg, realtime=realtime, sync_to_rig=False)
        return
    if isinstance(choice, UdpRigChoice):
        from .udp import UdpRig

        # the rig paces the loop: read waits for its next sample
        udp = UdpRig(choice.url, dt=dt, read_timeout_s=1.5 * dt, spin_s=spin_ms * 1e-3, motor=motor)
        try:
            if udp.participant_name and udp.participant_name != participant.name:
                raise InputError(
                    f"the rig at {choice.url} is set up for participant {udp.participant_name!r}, but this "
                    f"session is for {participant.name!r}"
                )
            yield OpenRig(udp, None, realtime=True, sync_to_rig=True)
        finally:
            udp.close()
        return
    from .hardware import open_hardware_rig

    grants: list[RealtimeGrant] = []
    hw = open_hardware_rig(
        choice.file,
        participant,
        realtime_priority=realtime_priority or choice.file.realtime.priority,
        grants=grants,
    )
    hw.start()  # everything is closed again if a part fails to start
    try:
        meta = {"rig_devices": hw.metadata(), "control_period_s": dt}  # the stimulator's own period beside ours
        yield OpenRig(hw, None, realtime=True, sync_to_rig=False, metadata=meta, grants=grants, summary=hw.io_summary)
    finally:
        hw.close()
