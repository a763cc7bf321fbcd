"""The experimenter at a rig: what a session asks of the person running it, and when.

Identification tests on a rig send currents in mA from 0, below and above the participant's threshold, and
each phase needs the arm set up by hand. So before the first test the experimenter confirms the largest
current the tests will send, having seen it per test, and before each phase sets the arm up. The person is
asked **last**: every option, file and limit is checked first, so that nobody confirms a current for a run
that is then refused.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Protocol, runtime_checkable

from ..defaults import DT_S
from ..model import Participant
from .idprotocols import IdentificationProtocol, Phase

__all__ = ["Operator", "top_currents"]


@runtime_checkable
class Operator(Protocol):
    """The experimenter, as a session on a rig asks for them (the command line asks at its terminal)."""

    def confirm_currents(self, participant: Participant, tops_mA: Mapping[str, float]) -> None:
        """Have the experimenter confirm the largest current the tests send (``tops_mA``: per test [mA]);
        raise :class:`~fesmpc.errors.InputError` if they do not. Nothing has been opened or stimulated."""
        ...

    def set_up(self, index: int, phase: Phase) -> None:
        """Have the experimenter set the arm up for phase ``index`` (lock it, lift the leg, free it); the
        device is at zero current meanwhile."""
        ...


def top_currents(participant: Participant, protocols: Sequence[IdentificationProtocol]) -> dict[str, float]:
    """The largest current each test sends to ``participant`` [mA], by test name.

    Parameters
    ----------
    participant : Participant
        Whose current range and limit the schedules use.
    protocols : sequence of IdentificationProtocol
        The tests.
    """
    return {p.name: max(float(c.max(initial=0.0)) for c in p.currents_mA(participant, DT_S)) for p in protocols}
