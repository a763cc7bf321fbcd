"""Rigs: what the session loop reads sensors from and sends stimulation to."""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np

from ..plant import Reading, SimulatedLeg

__all__ = ["Rig", "SimulatedRig"]


@runtime_checkable
class Rig(Protocol):
    """A leg-extension rig: sensors in, stimulation out.

    ``read()`` returns the sample of the current period, ``write(u)`` sends normalised stimulation for the
    next one, ``stop_stimulation()`` sets the stimulation to zero at once, ``close()`` releases the rig
    (stimulation off). ``true_state()`` returns ``[theta, omega, a, mu]`` for a simulation, None for hardware.
    """

    def read(self) -> Reading: ...

    def write(self, u: float) -> None: ...

    def stop_stimulation(self) -> None: ...

    def close(self) -> None: ...

    def true_state(self) -> np.ndarray | None: ...


class SimulatedRig:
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
        self.leg = leg
        self.stimulus = stimulus
        self.stimulating = False

    def read(self) -> Reading:
        """Sensor reading now."""
        return self.leg.read()

    def write(self, u: float) -> None:
        """Apply ``u`` for one control period."""
        self.stimulating = u > 0.0
        self.leg.write(u if self.stimulus is None else self.stimulus(u))

    def stop_stimulation(self) -> None:
        """Stimulation off (the simulation does not advance)."""
        self.stimulating = False

    def close(self) -> None:
        """Stimulation off."""
        self.stop_stimulation()

    def warmup(self) -> None:
        """Load the simulation's compiled kernels before a real-time run."""
        self.leg.warmup()

    def true_state(self) -> np.ndarray:
        """True ``[theta, omega, a, mu]`` of the simulated leg (the live array; do not modify)."""
        return self.leg.x
