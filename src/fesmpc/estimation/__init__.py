"""State estimation: the chapter's estimator (angle measured, velocity differentiated, activation integrated;
:mod:`~fesmpc.estimation.derivative`) and the extended Kalman filters that also estimate a disturbance and the
muscle's fitness for the offset-free and fatigue-aware NMPC (:mod:`~fesmpc.estimation.ekf`)."""

from .base import Estimator, EstimatorBase
from .derivative import InvalidMeasurementError, StateEstimator
from .ekf import OBSERVERS, DisturbanceEKF, EKFNoise, UnobservableDisturbanceError, check_offset_free

__all__ = [
    "Estimator",
    "EstimatorBase",
    "StateEstimator",
    "InvalidMeasurementError",
    "DisturbanceEKF",
    "EKFNoise",
    "OBSERVERS",
    "UnobservableDisturbanceError",
    "check_offset_free",
]
