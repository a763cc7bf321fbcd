"""The PC's limits on the knee motor (issue 21, safety): bound, slew, speed guard, zero torque where the
controller may not act, a non-finite command a controller failure; each intervention an event."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fesmpc.errors import InputError
from fesmpc.model.motor import MotorParams
from fesmpc.runtime.motor_guard import MotorGuard, MotorLimits

DT = 0.01


def _guard(**kw: float) -> MotorGuard:
    return MotorGuard(MotorLimits(**kw), DT)


def _kinds(g: MotorGuard) -> list[str]:
    return [e.kind for e in g.events]


def test_the_torque_rises_at_the_slew_limit_and_drops_to_zero_at_once():
    g = _guard(tau_max_Nm=40.0, max_slew_Nm_per_s=400.0)
    sent = [g.command(30.0, k, k * DT, may_control=True, omega_rad_s=0.0) for k in range(12)]
    assert sent[:8] == pytest.approx([4.0 * (k + 1) for k in range(7)] + [30.0])  # 4 N m per 10 ms, then there
    assert sent[8:] == [30.0] * 4
    assert _kinds(g) == ["motor_slew"]  # one episode, one event
    assert g.command(0.0, 12, 0.12, may_control=True, omega_rad_s=0.0) == 0.0  # toward zero: at once
    # a reversal passes through zero and then rises as from zero
    g.command(20.0, 13, 0.13, may_control=True, omega_rad_s=0.0)
    g.command(20.0, 14, 0.14, may_control=True, omega_rad_s=0.0)
    assert g.last_Nm == 8.0
    assert g.command(-20.0, 15, 0.15, may_control=True, omega_rad_s=0.0) == -4.0
    assert g.command(-20.0, 16, 0.16, may_control=True, omega_rad_s=0.0) == -8.0


def test_the_torque_is_limited_either_way_with_an_event():
    g = _guard(tau_max_Nm=10.0, max_slew_Nm_per_s=1e5)
    assert g.command(25.0, 0, 0.0, may_control=True, omega_rad_s=0.0) == 10.0
    assert g.command(-25.0, 1, 0.01, may_control=True, omega_rad_s=0.0) == -10.0
    assert _kinds(g) == ["motor_limit", "motor_limit"]
    assert "torque command 25.00 N m limited to +-10 N m" in g.events[0].detail


def test_no_torque_where_the_controller_may_not_act_or_the_knee_moves_too_fast():
    g = _guard(max_slew_Nm_per_s=1e5)
    assert g.command(20.0, 0, 0.0, may_control=False, omega_rad_s=0.0) == 0.0  # a bad reading, angle guard
    fast = math.radians(250.0)
    assert g.command(20.0, 1, 0.01, may_control=True, omega_rad_s=fast) == 0.0
    assert g.command(20.0, 2, 0.02, may_control=True, omega_rad_s=-fast) == 0.0
    assert g.command(20.0, 3, 0.03, may_control=True, omega_rad_s=math.nan) == 0.0  # a doubt: no torque
    assert g.command(20.0, 4, 0.04, may_control=True, omega_rad_s=math.radians(50.0)) == 20.0
    assert _kinds(g) == ["motor_speed_guard", "motor_speed_guard_cleared"]
    assert "250 deg/s, above 200 deg/s" in g.events[0].detail


def test_a_non_finite_command_is_a_controller_failure_and_forgets_the_torque():
    g = _guard(max_slew_Nm_per_s=1e5)
    g.command(20.0, 0, 0.0, may_control=True, omega_rad_s=0.0)
    assert g.command(math.nan, 1, 0.01, may_control=True, omega_rad_s=0.0) is None
    assert g.command(math.inf, 2, 0.02, may_control=True, omega_rad_s=0.0) is None
    assert g.last_Nm == 0.0  # the caller sends zero: the next rise starts from there


def test_any_command_sequence_keeps_the_bound_and_the_slew(rng):
    lim = MotorLimits(tau_max_Nm=30.0, max_slew_Nm_per_s=300.0, max_speed_deg_s=200.0)
    g = MotorGuard(lim, DT)
    cmds = rng.normal(0.0, 40.0, 2000)
    speeds = rng.normal(0.0, 2.0, 2000)  # rad/s: now and then above 200 deg/s
    ok = rng.random(2000) > 0.05
    sent = np.array([g.command(c, k, k * DT, may_control=m, omega_rad_s=w) for k, (c, w, m) in
                     enumerate(zip(cmds, speeds, ok))])  # fmt: skip
    assert np.all(np.abs(sent) <= lim.tau_max_Nm)
    prev = np.concatenate([[0.0], sent[:-1]])
    grow = np.abs(sent) > np.abs(prev)
    assert np.all(np.abs(sent[grow]) - np.where(sent[grow] * prev[grow] > 0, np.abs(prev[grow]), 0.0) <= 3.0 + 1e-12)
    assert np.all(sent[~ok] == 0.0) and np.all(sent[np.degrees(np.abs(speeds)) > 200.0] == 0.0)


def test_limits_are_checked_and_never_above_the_motors_bound():
    assert MotorLimits.for_motor(MotorParams(tau_max_Nm=25.0)).tau_max_Nm == 25.0
    with pytest.raises(InputError, match=r"may not exceed the motor's bound tau_max_Nm = 25 N m"):
        MotorLimits.for_motor(MotorParams(tau_max_Nm=25.0), tau_max_Nm=30.0)
    with pytest.raises(InputError, match=r"MotorLimits.max_slew_Nm_per_s must be in \(0, 100000\]"):
        MotorLimits(max_slew_Nm_per_s=0.0)
    with pytest.raises(InputError, match=r"MotorLimits.max_speed_deg_s must be in \(0, 2000\], got nan"):
        MotorLimits(max_speed_deg_s=math.nan)
