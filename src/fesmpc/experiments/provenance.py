"""What every trial's metadata says about where it came from: whose leg the simulation was, and the software
that ran it (shared by the controller trials of :mod:`~fesmpc.experiments.run` and the identification tests
of :mod:`~fesmpc.experiments.idrun`)."""

from __future__ import annotations

import datetime as _dt
import platform
from dataclasses import asdict
from typing import Any

import numpy as np

from .._version import __version__
from ..model import Participant, load_participant
from .config import RunConfig
from .idprotocols import IdentificationProtocol
from .protocols import Protocol

__all__ = ["leg_participant", "provenance", "common_metadata"]


def leg_participant(cfg: RunConfig, part: Participant) -> Participant:
    """Whose leg the simulation is: ``cfg.plant_participant`` (loaded if a name or file), else ``part``.

    Parameters
    ----------
    cfg : RunConfig
        The trial settings.
    part : Participant
        The controller's participant.
    """
    p = cfg.plant_participant
    if p is None:
        return part
    return p if isinstance(p, Participant) else load_participant(p)


def common_metadata(cfg: RunConfig, part: Participant, protocol: Protocol | IdentificationProtocol) -> dict[str, Any]:
    """The metadata every trial has: participant, protocol, plant or rig, whose leg, seed, fatigue in the
    plant, stimulation settings, and :func:`provenance`.

    Parameters
    ----------
    cfg : RunConfig
        The trial settings.
    part : Participant
        The controller's (or the test's) participant.
    protocol : Protocol or IdentificationProtocol
        The protocol (``name``, ``source``, ``fatigue``).
    """
    leg = cfg.plant_participant
    return {
        "participant": part.name,
        "participant_source": part.source,
        "protocol": protocol.name,
        "protocol_source": protocol.source,
        "plant": "rig" if cfg.on_rig else cfg.plant,
        "plant_participant": (leg.name if isinstance(leg, Participant) else leg) or part.name,
        "rig": str(cfg.rig_choice),
        "realtime": cfg.realtime or cfg.on_rig,
        "seed": cfg.seed,
        "fatigue_in_plant": protocol.fatigue,
        "stimulation": asdict(part.stimulation),
        **provenance(),
    }


def provenance() -> dict[str, Any]:
    """``versions`` (fesmpc, Python, numpy, scipy, numba) and ``created`` (UTC, to the second)."""
    import numba
    import scipy

    return {
        "versions": {
            "fesmpc": __version__,
            "python": platform.python_version(),
            "numpy": np.__version__,
            "scipy": scipy.__version__,
            "numba": numba.__version__,
        },
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }
