"""Rigs: what the session loop reads sensors from and sends stimulation to.

:class:`Rig` is the whole role, every method the loop calls; :class:`RigBase` supplies what a rig without
the optional parts does (no compiled code to load, no simulated state, no hard limit of its own, incidents
kept in :attr:`RigBase.events`). The rigs: the in-process simulated leg (:class:`SimulatedRig`), a network rig
(:class:`~fesmpc.runtime.udp.UdpRig`) and hardware (:class:`~fesmpc.runtime.hardware.HardwareRig`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..errors import InputError
from ..plant import Reading, SimulatedLeg
from ..plant.hybrid import HybridLeg

__all__ = ["Rig", "RigBase", "SimulatedRig"]


@runtime_checkable
class Rig(Protocol):
    """A leg-extension rig: sensors in, stimulation out.

    Attributes
    ----------
    u_max : float
        Largest normalised stimulation the rig itself accepts [-] (its own hard limit, 1 where it has none);
        the session's supervisor limits the command to the stricter of this and the participant's limit.
    inputs : tuple of str
        The actuators it drives, by name (:class:`~fesmpc.model.actuators.Actuators`): ``("stim",)``, or
        ``("stim", "motor_Nm")`` for a hybrid machine with a knee motor. The session checks that the
        controller's inputs are the rig's before it starts.
    """

    u_max: float
    inputs: tuple[str, ...]

    def read(self) -> Reading:
        """The sample of the current period."""
        ...

    def write(self, u: float, current_mA: float, *, motor_Nm: float = 0.0) -> None:
        """Send the stimulation for the next period: normalised ``u`` [-] and the current it stands for
        through the participant's conversion [mA] (0 when ``u`` is 0); on a rig with a knee motor
        (``"motor_Nm"`` in :attr:`inputs`) its torque [N m] too (positive extends the knee). A rig without a
        motor refuses a torque that is not 0."""
        ...

    def delivered_mA(self) -> float:
        """The stimulation current in force as the rig last confirmed it [mA]: what the stimulator
        acknowledged (quantised by the device), what a network rig reported applying, or, for a simulation
        with no device between the command and the muscle, the current last written."""
        ...

    def stop_stimulation(self) -> None:
        """Stimulation to zero at once (on hardware: the stop command; the session is over)."""
        ...

    def pause(self) -> None:
        """Stimulation to zero between two phases of a sequence, the rig kept ready for the next one (on
        hardware: zero current, acknowledged; if it is not, the rig is stopped)."""
        ...

    def close(self) -> None:
        """Release the rig (stimulation off)."""
        ...

    def true_state(self) -> np.ndarray | None:
        """``[theta, omega, a, mu]`` of a simulation, None for a person."""
        ...

    def warmup(self) -> None:
        """Load compiled code before a real-time run (a no-op where there is none)."""
        ...

    def drain_events(self) -> list[dict[str, Any]]:
        """The incidents since the last call (``kind``, ``detail``), for the session's log."""
        ...


class RigBase(ABC):
    """What a :class:`Rig` without the optional parts does; a rig subclasses it and writes the rest.

    Attributes
    ----------
    u_max : float
        No hard limit of the rig's own (1).
    inputs : tuple of str
        Stimulation only (``("stim",)``).
    events : list of dict
        Incidents not drained yet (``kind``, ``detail``, more keys allowed).
    """

    u_max: float = 1.0
    inputs: tuple[str, ...] = ("stim",)

    def __init__(self) -> None:
        self.events: list[dict[str, Any]] = []

    def true_state(self) -> np.ndarray | None:
        """None: a person has no simulated state."""
        return None

    def warmup(self) -> None:  # noqa: B027 - a default: most rigs have nothing to load
        """Nothing to load."""

    @abstractmethod
    def stop_stimulation(self) -> None:
        """Stimulation to zero at once (each rig's own)."""

    def pause(self) -> None:
        """Between phases, a rig whose stop does not end it just stops (see :meth:`Rig.pause`)."""
        self.stop_stimulation()

    def drain_events(self) -> list[dict[str, Any]]:
        """The incidents in :attr:`events`, which is emptied."""
        out, self.events[:] = list(self.events), []
        return out

    def no_motor(self, motor_Nm: float) -> None:
        """Refuse a motor torque on a rig without a motor (the session never sends one; a caller that does has
        a bug: nothing is sent)."""
        if motor_Nm != 0.0:
            raise InputError(f"{type(self).__name__} has no knee motor (inputs {self.inputs}); got {motor_Nm!r} N m")


class SimulatedRig(RigBase):
    """The in-process simulated leg as a rig (each ``write`` advances the simulation by one period).

    Parameters
    ----------
    leg : SimulatedLeg
        The simulated leg.
    stimulus : callable, optional
        What the leg's muscle receives for the controller's normalised stimulation ``u`` [-] (default: ``u``
        itself). A leg of another participant (a mismatch study) gets ``u`` through the current: the
        controller's participant's ``I(u)``, then the leg's ``u(I)``.
    """

    def __init__(self, leg: SimulatedLeg, stimulus: Callable[[float], float] | None = None) -> None:
        super().__init__()
        self.leg = leg
        self.stimulus = stimulus
        self.stimulating = False
        self._current_mA = 0.0
        self.inputs = leg.inputs  # a hybrid leg declares the knee motor among them
        self._hybrid = leg if isinstance(leg, HybridLeg) else None
        self.motor_Nm = 0.0

    def read(self) -> Reading:
        """Sensor reading now."""
        return self.leg.read()

    def write(self, u: float, current_mA: float, *, motor_Nm: float = 0.0) -> None:
        """Apply ``u`` (and the motor's torque, on a hybrid leg) for one control period.

        Parameters
        ----------
        u : float
            Normalised stimulation [-].
        current_mA : float
            The current it stands for [mA] (what the simulated muscle is delivered: no device in between).
        motor_Nm : float
            The knee motor's torque [N m], positive extends (a leg without a motor: only 0).
        """
        self.stimulating = u > 0.0
        self._current_mA = current_mA
        felt = u if self.stimulus is None else self.stimulus(u)
        if self._hybrid is not None:
            self.motor_Nm = motor_Nm
            self._hybrid.write((felt, motor_Nm))
        else:
            self.no_motor(motor_Nm)
            self.leg.write(felt)

    def delivered_mA(self) -> float:
        """The current last written [mA]: a simulation delivers what it was sent."""
        return self._current_mA

    def stop_stimulation(self) -> None:
        """Stimulation off, and the motor's torque (the simulation does not advance)."""
        self.stimulating = False
        self._current_mA = 0.0
        self.motor_Nm = 0.0

    def close(self) -> None:
        """Stimulation off."""
        self.stop_stimulation()

    def warmup(self) -> None:
        """Load the simulation's compiled kernels before a real-time run."""
        self.leg.warmup()

    def true_state(self) -> np.ndarray:
        """True ``[theta, omega, a, mu]`` of the simulated leg (the live array; do not modify)."""
        return self.leg.x
