"""fesmpc: gradient-projection nonlinear MPC of functional electrical stimulation of the quadriceps.

The public API is re-exported here lazily (importing :mod:`fesmpc` does not import numba or compile anything).
"""

from __future__ import annotations

import importlib
from typing import Any

from ._version import __version__

_EXPORTS = {
    # model
    "KneeParams": "fesmpc.model",
    "KneeModel": "fesmpc.model",
    "Participant": "fesmpc.model",
    "load_participant": "fesmpc.model",
    "list_participants": "fesmpc.model",
    "check_derivative": "fesmpc.model",
    "MuscleModel": "fesmpc.model",
    "HILL": "fesmpc.model",
    "SIGMOID": "fesmpc.model",
    # control
    "NMPC": "fesmpc.control.nmpc",
    "LQR": "fesmpc.control.lqr",
    "PID": "fesmpc.control.pid",
    "OCP": "fesmpc.control.ocp",
    "QuadraticCost": "fesmpc.control.ocp",
    "InputBox": "fesmpc.control.ocp",
    "GradientProjection": "fesmpc.control.gpm",
    "GPMSolver": "fesmpc.control.gpm",
    "solve_ocp": "fesmpc.control.gpm",
    "HybridNMPC": "fesmpc.control.hybrid_nmpc",
    "HybridOCP": "fesmpc.control.hybrid_ocp",
    "HybridSolver": "fesmpc.control.hybrid_ocp",
    "SwitchingController": "fesmpc.control.switching",
    "SwitchingLaw": "fesmpc.control.switching",
    "ReferenceSchedule": "fesmpc.control.reference",
    "ReferenceTrajectory": "fesmpc.control.reference",
    # experiments
    "run_protocol": "fesmpc.experiments.run",
    "run": "fesmpc.experiments.run",
    "RunConfig": "fesmpc.experiments.run",
    "load_protocol": "fesmpc.experiments.protocols",
    "TrialResult": "fesmpc.results",
    "SimulatedLeg": "fesmpc.plant",
    "make_plant": "fesmpc.plant",
    "StateEstimator": "fesmpc.estimation",
    "DisturbanceEKF": "fesmpc.estimation",
    "EKFNoise": "fesmpc.estimation",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'fesmpc' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)


def __dir__() -> list[str]:
    return sorted(__all__)
