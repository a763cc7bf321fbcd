"""The knee–quadriceps model: parameters, participants, symbolic definition, compiled kernels.

The names are re-exported lazily (``from fesmpc.model import Participant`` loads the participants' module,
not the model's SciPy and SymPy), so that the command line starts without them.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the names, for the type checker (each "as" marks a re-export)
    from .check import DerivativeCheck as DerivativeCheck, check_derivative as check_derivative
    from .knee import (
        KneeModel as KneeModel,
        Linearization as Linearization,
        ModelDimensionError as ModelDimensionError,
        UnreachableAngleError as UnreachableAngleError,
    )
    from .params import LB_TO_KG as LB_TO_KG, PARAM_NAMES as PARAM_NAMES, KneeParams as KneeParams
    from .participants import (
        Participant as Participant,
        ParticipantFileError as ParticipantFileError,
        PIDGains as PIDGains,
        Stimulation as Stimulation,
        VirtualProfile as VirtualProfile,
        list_participants as list_participants,
        load_participant as load_participant,
    )
    from .symbolic import HILL as HILL, SIGMOID as SIGMOID, MuscleModel as MuscleModel, knee_dynamics as knee_dynamics

_EXPORTS = {
    "DerivativeCheck": "check",
    "check_derivative": "check",
    "KneeModel": "knee",
    "Linearization": "knee",
    "ModelDimensionError": "knee",
    "UnreachableAngleError": "knee",
    "LB_TO_KG": "params",
    "PARAM_NAMES": "params",
    "KneeParams": "params",
    "Participant": "participants",
    "ParticipantFileError": "participants",
    "PIDGains": "participants",
    "Stimulation": "participants",
    "VirtualProfile": "participants",
    "list_participants": "participants",
    "load_participant": "participants",
    "HILL": "symbolic",
    "SIGMOID": "symbolic",
    "MuscleModel": "symbolic",
    "knee_dynamics": "symbolic",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'fesmpc.model' has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)


def __dir__() -> list[str]:
    return sorted(__all__)
