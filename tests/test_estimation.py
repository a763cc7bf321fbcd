"""Estimation from the measured angle and the stimulation sent."""

import math

import numpy as np
import pytest

from fesmpc.estimation import InvalidMeasurementError, StateEstimator


def test_activation_observer_is_exact_for_held_stimulation():
    est = StateEstimator(Ta=0.16, dt=0.01)
    est.reset()
    u = np.r_[np.full(30, 0.8), np.full(30, 0.2)]
    a_true = 0.0
    for k in range(60):
        x = est.update(0.7, u[k - 1] if k else 0.0)
        assert x[2] == pytest.approx(a_true, abs=1e-12)
        a_true = u[k] + (a_true - u[k]) * math.exp(-0.01 / 0.16)


@pytest.mark.parametrize("tau", [None, 0.02])
def test_velocity_of_a_ramp(tau):
    est = StateEstimator(Ta=0.16, dt=0.01, velocity_filter_s=tau)
    est.reset()
    for k in range(100):
        x = est.update(0.3 + 0.5 * k * 0.01, 0.0)
    assert x[1] == pytest.approx(0.5, rel=1e-6)


def test_filter_smooths_quantisation_noise(rng):
    q = 2 * math.pi / 4000
    angles = [round((0.7 + 0.001 * math.sin(0.05 * k)) / q) * q for k in range(500)]
    spreads = []
    for tau in (None, 0.03):
        est = StateEstimator(Ta=0.16, dt=0.01, velocity_filter_s=tau)
        est.reset()
        w = [est.update(a, 0.0)[1] for a in angles]
        spreads.append(np.std(w[50:]))
    assert spreads[1] < 0.5 * spreads[0]


def test_nan_reading_is_an_error():
    est = StateEstimator(Ta=0.16, dt=0.01)
    est.reset()
    with pytest.raises(InvalidMeasurementError, match="measured angle must be finite, got nan"):
        est.update(float("nan"), 0.0)


def test_bad_settings():
    with pytest.raises(ValueError, match="`Ta` must be > 0 s"):
        StateEstimator(Ta=0.0, dt=0.01)
    with pytest.raises(ValueError, match="`velocity_filter_s`"):
        StateEstimator(Ta=0.1, dt=0.01, velocity_filter_s=-1)
