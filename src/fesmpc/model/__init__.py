"""The knee–quadriceps model: parameters, participants, symbolic definition, compiled kernels."""

from .check import DerivativeCheck, check_derivative
from .knee import KneeModel, Linearization, ModelDimensionError, UnreachableAngleError
from .params import LB_TO_KG, PARAM_NAMES, KneeParams
from .participants import (
    Participant,
    ParticipantFileError,
    PIDGains,
    Stimulation,
    VirtualProfile,
    list_participants,
    load_participant,
)
from .symbolic import HILL, SIGMOID, MuscleModel, knee_dynamics

__all__ = [
    "DerivativeCheck",
    "check_derivative",
    "KneeModel",
    "Linearization",
    "ModelDimensionError",
    "UnreachableAngleError",
    "LB_TO_KG",
    "PARAM_NAMES",
    "KneeParams",
    "Participant",
    "ParticipantFileError",
    "PIDGains",
    "Stimulation",
    "VirtualProfile",
    "list_participants",
    "load_participant",
    "HILL",
    "SIGMOID",
    "MuscleModel",
    "knee_dynamics",
]
