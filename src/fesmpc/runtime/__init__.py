"""The session loop and what it needs to drive a leg: rigs, clocks, the safety supervisor."""

from .loop import SessionRecord, run_session
from .rig import Rig, SimulatedRig
from .safety import Supervisor, SupervisorConfig

__all__ = ["SessionRecord", "run_session", "Rig", "SimulatedRig", "Supervisor", "SupervisorConfig"]
