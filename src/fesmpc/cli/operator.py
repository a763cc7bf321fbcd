"""The experimenter at this terminal, as an :class:`~fesmpc.experiments.operator.Operator`: the command line
asks them to confirm the largest current of identification tests on a rig (after every other check), and to
set the arm up before each phase."""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping

from ..errors import InputError
from ..experiments.idprotocols import Phase
from ..model import Participant

__all__ = ["TerminalOperator"]


def _ask(prompt: str) -> str:
    """A line from the experimenter at the terminal; a closed input is bad input, not a crash."""
    try:
        return input(prompt)
    except EOFError:
        raise InputError("the experimenter's input closed; nothing more is stimulated") from None


class TerminalOperator:
    """The experimenter at the terminal of ``fesmpc run`` / ``fesmpc collect-id`` on a rig."""

    def confirm_currents(self, participant: Participant, tops_mA: Mapping[str, float]) -> None:
        """Show the largest current of each test, and have the experimenter type the largest of all.

        Parameters
        ----------
        participant : Participant
            Whose tests.
        tops_mA : mapping of str to float
            Largest current per test [mA].
        """
        if not sys.stdin.isatty():
            raise InputError(
                "identification tests on a rig ask the experimenter before each phase: run them from a terminal "
                "(standard input is not one)"
            )
        for name, top in tops_mA.items():
            print(f"  {name}: up to {top:g} mA")
        top = max(tops_mA.values())
        typed = _ask(
            f"participant {participant.name}: the tests send up to {top:g} mA (its limit I_max_mA = "
            f"{participant.stimulation.I_max_mA:g} mA). Type {top:g} to confirm: "
        ).strip()
        try:
            ok = abs(float(typed) - top) < 1e-9
        except ValueError:
            ok = False
        if not ok:
            raise InputError(f"not confirmed (typed {typed!r}); nothing was stimulated")

    def set_up(self, index: int, phase: Phase) -> None:
        """Ask the experimenter to set the arm up for a phase (Enter goes on, Ctrl-C stops).

        Parameters
        ----------
        index : int
            The phase's number in its test.
        phase : Phase
            Its setup (locked, release, free) and angle.
        """
        angle = math.nan if phase.angle is None else math.degrees(phase.angle)
        what = {
            "locked": f"lock the arm at {angle:g} deg (load cell connected)",
            "release": f"lift the leg to {angle:g} deg and hold it; after Enter, let go",
            "free": "unlock the arm and leave the leg free, at rest",
        }[phase.setup]
        _ask(f"phase {index}: {what}, then press Enter (Ctrl-C stops; nothing stimulates meanwhile) ")
