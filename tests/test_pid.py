"""The PID comparison controller."""

import math

import numpy as np
import pytest

from fesmpc.control.ocp import InputBox
from fesmpc.control.pid import PID
from fesmpc.control.reference import ReferenceSchedule, ReferenceTrajectory
from fesmpc.model import PIDGains

DEG = math.pi / 180


def _ref(model_p1, n=100):
    return ReferenceTrajectory(model_p1, ReferenceSchedule.from_degrees([(0, 40)]), 0.01, n, 50)


def test_pid_law_and_anti_windup(model_p1):
    pid = PID(PIDGains(kp=2.0, ki=4.0, kd=0.1), InputBox(0.0, 0.5))
    pid.set_reference(_ref(model_p1))
    x = np.array([40 * DEG + 0.1, 0.2, 0.0])
    u = pid.step(x, 0)
    assert u == pytest.approx(2.0 * 0.1 + 4.0 * 0.1 * 0.01 + 0.1 * 0.2, rel=1e-12)
    # a large error saturates the output: the integral stops growing
    big = np.array([90 * DEG, 0.0, 0.0])
    for k in range(1, 50):
        assert pid.step(big, k) == 0.5
    frozen = pid.integral
    pid.step(big, 50)
    assert pid.integral == frozen
    # error of the other sign: integrating out of saturation is allowed at once
    pid.step(np.array([40 * DEG - 0.001, 0.0, 0.0]), 51)  # back inside the limits: integrates again
    assert pid.integral < frozen


def test_pid_is_off_before_regulation(model_p1):
    pid = PID(PIDGains(2, 4, 0.1))
    pid.set_reference(
        ReferenceTrajectory(model_p1, ReferenceSchedule.from_degrees([(0, None), (1, 40)]), 0.01, 200, 50)
    )
    assert pid.step(np.array([1.5, 0.0, 0.0]), 10) == 0.0
    assert pid.integral == 0.0
    assert pid.step(np.array([1.5, 0.0, 0.0]), 150) > 0.0
