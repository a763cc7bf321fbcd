"""The NMPC and LQR controllers: the receding-horizon loop, references at run time, bad input."""

import dataclasses
import math

import numpy as np
import pytest

from fesmpc.control.base import InvalidEstimateError
from fesmpc.control.lqr import LQR
from fesmpc.control.nmpc import NMPC
from fesmpc.control.ocp import OCPDefinitionError
from fesmpc.control.reference import ReferenceSchedule, ReferenceTrajectory
from fesmpc.model import UnreachableAngleError
from fesmpc.plant import SimulatedLeg

DEG = math.pi / 180


def _loop(ctrl, part, ref, steps):
    leg = SimulatedLeg(part.params)
    th = np.zeros(steps)
    us = np.zeros(steps)
    for k in range(steps):
        x = leg.x[:3].copy()
        us[k] = ctrl.step(x, k)
        leg.write(us[k])
        th[k] = x[0]
    return th, us


@pytest.mark.parametrize("step", ["adaptive", "bb"])
def test_nmpc_regulates_and_follows_reference_changes(p1, model_p1, step):
    sched = ReferenceSchedule.from_degrees([(0, None), (1.0, 40), (7.0, 20)])
    ref = ReferenceTrajectory(model_p1, sched, 0.01, 1300, 50)
    ctrl = NMPC.for_participant(p1, model=model_p1, iterations=5, step=step)
    ctrl.set_reference(ref)
    th, us = _loop(ctrl, p1, ref, 1300)
    assert np.all(us[:100] == 0.0)  # off before regulation starts
    assert np.all((us >= 0) & (us <= 1))
    assert abs(np.rad2deg(th[600:650]).mean() - 40) < 0.5  # before the horizon sees the change at 7 s
    assert abs(np.rad2deg(th[1250:1300]).mean() - 20) < 0.5
    info = ctrl.info()
    assert info.iterations == 5 and info.solve_time_s > 0 and np.isfinite(info.J) and np.isfinite(info.grad_norm)


def test_reference_replaced_at_run_time_without_rebuilding(p1, model_p1):
    ctrl = NMPC.for_participant(p1, model=model_p1, iterations=5)
    solver = ctrl.solver
    ctrl.set_reference(ReferenceTrajectory(model_p1, ReferenceSchedule.from_degrees([(0, 40)]), 0.01, 800, 50))
    leg = SimulatedLeg(p1.params)
    for k in range(800):
        if k == 200:
            ctrl.set_reference(ReferenceTrajectory(model_p1, ReferenceSchedule.from_degrees([(0, 25)]), 0.01, 800, 50))
        x = leg.x[:3].copy()
        leg.write(ctrl.step(x, k))
    assert ctrl.solver is solver
    assert abs(np.rad2deg(leg.x[0]) - 25) < 1.0


def test_same_inputs_same_output_after_reset(p1, model_p1):
    ref = ReferenceTrajectory(model_p1, ReferenceSchedule.from_degrees([(0, 40)]), 0.01, 50, 50)
    ctrl = NMPC.for_participant(p1, model=model_p1, iterations=3)
    ctrl.set_reference(ref)
    xs = [np.array([1.2 - 0.01 * k, 0.0, 0.1]) for k in range(20)]
    a = [ctrl.step(x, k) for k, x in enumerate(xs)]
    ctrl.reset()
    b = [ctrl.step(x, k) for k, x in enumerate(xs)]
    assert a == b


def test_terminal_weight_per_reference(p1, model_p1):
    ref = ReferenceTrajectory(model_p1, ReferenceSchedule.from_degrees([(0, 60)]), 0.01, 10, 50)
    fixed = NMPC.for_participant(p1, model=model_p1)
    per = NMPC.for_participant(p1, model=model_p1, terminal="per_reference")
    for c in (fixed, per):
        c.set_reference(ref)
        c.step(np.array([1.0, 0.0, 0.1]), 0)
    P40 = model_p1.terminal_weight(40 * DEG, p1.Q, p1.R)
    P60 = model_p1.terminal_weight(60 * DEG, p1.Q, p1.R)
    assert np.allclose(fixed.solver._P, P40) and np.allclose(per.solver._P, P60)
    assert not np.allclose(P40, P60)


@pytest.mark.parametrize("bad", [[np.nan, 0, 0], [0.7, np.inf, 0.1], [0.7, 0.0, -np.nan]])
def test_nan_estimate_is_an_error_not_a_nan_stimulation(p1, model_p1, bad):
    ctrl = NMPC.for_participant(p1, model=model_p1)
    ctrl.set_reference(ReferenceTrajectory(model_p1, ReferenceSchedule.from_degrees([(0, 40)]), 0.01, 10, 50))
    with pytest.raises(InvalidEstimateError, match="state estimate must be finite"):
        ctrl.step(np.array(bad, dtype=float), 0)
    lqr = LQR.for_participant(p1, model=model_p1)
    lqr.set_reference(ReferenceTrajectory(model_p1, ReferenceSchedule.from_degrees([(0, 40)]), 0.01, 10, 50))
    with pytest.raises(InvalidEstimateError):
        lqr.step(np.array(bad, dtype=float), 0)


def test_infeasible_reference_is_an_error(model_p1):
    with pytest.raises(UnreachableAngleError, match="cannot hold 95.000 deg"):
        ReferenceTrajectory(model_p1, ReferenceSchedule.from_degrees([(0, 40), (1, 95)]), 0.01, 200, 50)


def test_reference_schedule_errors():
    with pytest.raises(ValueError, match="must start at t = 0"):
        ReferenceSchedule.from_degrees([(1.0, 40)])
    with pytest.raises(ValueError, match="start times must increase"):
        ReferenceSchedule.from_degrees([(0, 40), (5, 20), (5, 30)])


def test_nmpc_without_reference(p1, model_p1):
    ctrl = NMPC.for_participant(p1, model=model_p1)
    with pytest.raises(OCPDefinitionError, match="no reference"):
        ctrl.step(np.zeros(3), 0)


def test_lqr_gain_stabilises_linearisation_and_regulates(p1, model_p1):
    lqr = LQR.for_participant(p1, model=model_p1)
    lin = model_p1.linearize(40 * DEG)
    K = lqr.gain(40 * DEG)
    assert np.all(np.linalg.eigvals(lin.A - lin.B @ K[None, :]).real < 0)
    ref = ReferenceTrajectory(model_p1, ReferenceSchedule.from_degrees([(0, 40)]), 0.01, 600, 50)
    lqr.set_reference(ref)
    th, us = _loop(lqr, p1, ref, 600)
    assert abs(np.rad2deg(th[-50:]).mean() - 40) < 0.5
    assert np.all((us >= 0) & (us <= 1))


def test_current_limit_bounds_the_nmpc(p1, model_p1):
    from dataclasses import replace

    limited = replace(p1, stimulation=replace(p1.stimulation, I_max_mA=40.0))
    ctrl = NMPC.for_participant(limited, model=model_p1, iterations=5)
    ctrl.set_reference(ReferenceTrajectory(model_p1, ReferenceSchedule.from_degrees([(0, 20)]), 0.01, 200, 50))
    _, us = _loop(ctrl, limited, ctrl._reference, 200)
    assert us.max() <= limited.stimulation.u_max + 1e-15
    assert limited.current_mA(us).max() <= 40.0 + 1e-9
    assert us.max() == pytest.approx(limited.stimulation.u_max)  # the limit was reached


def test_with_iterations_returns_a_new_controller_and_leaves_the_original_unchanged(p1, model_p1):
    ref = ReferenceTrajectory(model_p1, ReferenceSchedule.from_degrees([(0, 40)]), 0.01, 200, 50)
    ctrl = NMPC.for_participant(p1, model=model_p1, iterations=2, step="bb", terminal="per_reference", preview=True)
    ctrl.set_reference(ref)
    before = ctrl.solver.method
    other = ctrl.with_iterations(7)
    assert other is not ctrl and other.solver is not ctrl.solver
    assert ctrl.solver.method == before and ctrl.solver.method.max_iter == 2
    assert other.solver.method == dataclasses.replace(before, max_iter=7)
    assert (other.terminal, other.preview, other.ocp.N, other.dt) == (ctrl.terminal, ctrl.preview, ctrl.ocp.N, ctrl.dt)
    x = np.array([60 * DEG, 0.0, 0.0])
    other.step(x, 0)  # the reference came along
    assert other.info().iterations == 7
    ctrl.step(x, 0)
    assert ctrl.info().iterations == 2
