"""The hybrid machine through the session loop (issue 21, the actuator vector): the controller's
``(stim, motor_Nm)`` reaches the simulated hybrid leg through the supervisor (the stimulation's rules) and the
motor guard (the torque's), the estimator gets the torque held, the time series and the log carry the motor's
columns, and the stop paths leave both actuators at zero. One-input sessions keep their columns and files."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fesmpc.control.pid import PID
from fesmpc.control.reference import ReferenceSchedule, ReferenceTrajectory
from fesmpc.control.switching import SwitchingController, holding_stimulation
from fesmpc.errors import InputError
from fesmpc.estimation import DisturbanceEKF, StateEstimator
from fesmpc.model import KneeModel, load_participant
from fesmpc.model.actuators import hybrid
from fesmpc.model.params import LB_TO_KG
from fesmpc.plant import make_plant
from fesmpc.plant.hybrid import make_hybrid_plant
from fesmpc.runtime.log import COLUMNS, STIMULATION_COLUMNS, SessionLog, read_log
from fesmpc.runtime.loop import run_session
from fesmpc.runtime.motor_guard import MotorGuard, MotorLimits
from fesmpc.runtime.rig import SimulatedRig

DT = 0.01
LOAD = 15 * LB_TO_KG
P1 = load_participant("P1")


class _Constant:
    """A controller that always asks the same command (a tuple: the hybrid machine's two inputs)."""

    name, dt, horizon = "constant", DT, 0

    def __init__(self, cmd) -> None:
        self.cmd = cmd

    def reset(self) -> None:
        pass

    def warmup(self) -> None:
        pass

    def set_reference(self, reference) -> None:
        pass

    def step(self, x_est, k):
        return np.array(self.cmd, dtype=float) if isinstance(self.cmd, (tuple, list)) else self.cmd

    def info(self):
        from fesmpc.control.base import StepInfo

        return StepInfo()


def _reference(model, seconds, start=1.0):
    n = int(round(seconds / DT))
    segments = [(0.0, None), (start, 40.0)] if start > 0 else [(0.0, 40.0)]
    return ReferenceTrajectory(model, ReferenceSchedule.from_degrees(segments), DT, n, 0), n


def _switching_session(seconds, log=None):
    loaded = P1.params.with_load(LOAD)
    model = KneeModel(loaded)
    leg = make_hybrid_plant(P1, "exact", m_load=LOAD, fatigue=True)
    ekf = DisturbanceEKF.for_participant(P1, KneeModel(P1.motor.attached(loaded)), DT, "fatigue")
    fes = PID.for_participant(P1, feedforward=holding_stimulation(model, ekf, P1.stimulation.u_max))
    ctrl = SwitchingController(fes, PID.for_motor(P1.motor, model), ekf, hybrid(P1.motor), P1.params.Ta)
    ref, n = _reference(model, seconds)
    rig = SimulatedRig(leg)
    guard = MotorGuard(MotorLimits.for_motor(P1.motor), DT)
    rec = run_session(rig, ekf, ctrl, ref, n, P1.stimulation, motor_guard=guard, log=log)
    return rec, ref, ctrl, rig


def test_switching_runs_through_the_session_loop_and_holds_the_angle(tmp_path):
    log = SessionLog(tmp_path / "s.jsonl", {"protocol": "hybrid"}, columns=COLUMNS)
    rec, ref, ctrl, rig = _switching_session(150.0, log)
    s = rec.series
    assert rec.completed and len(s) == 15000
    err = np.degrees(s.theta - ref.theta[: len(s)])
    for start in np.arange(5.0, 140.0, 10.0):  # every 10 s window holds within 1 deg RMS, hand-overs included
        w = s.window(start, start + 10.0)
        assert np.sqrt(np.mean(err[w] ** 2)) < 1.0, start
    hand = ctrl.switcher.handovers
    assert [h.to for h in hand][:2] == ["motor", "fes"]  # to the motor and back, on the observer's fitness
    # the motor's columns: what the controller asked and what was sent, within the bound, and the log has them
    assert np.all(np.isfinite(s.motor_Nm)) and np.max(np.abs(s.motor_Nm)) <= P1.motor.tau_max_Nm
    holding = s.window(hand[0].t_s + 1.0, hand[1].t_s)
    assert np.all(s.u[holding] == 0.0) and np.all(s.motor_Nm[holding] > 5.0)  # the motor holds, the muscle rests
    assert np.allclose(s.motor_Nm[holding], s.motor_cmd_Nm[holding])  # nothing limited while it holds steadily
    back = read_log(tmp_path / "s.jsonl").series
    assert np.array_equal(back.motor_Nm, s.motor_Nm) and np.array_equal(back.u, s.u)
    assert rig.motor_Nm == 0.0 and not rig.stimulating  # the way out: both actuators off


def test_the_motor_guard_limits_the_torque_and_both_stop_outside_the_safe_range():
    # a controller that asks 40 N m of extension and some stimulation from the first sample: the torque rises
    # at the slew limit, the speed guard cuts it while the leg swings, and once the knee passes full extension
    # (below 2 deg) the supervisor's angle guard turns both off
    leg = make_hybrid_plant(P1, "exact")
    model = KneeModel(P1.params)
    ref, n = _reference(model, 3.0, start=0.0)
    limits = MotorLimits.for_motor(P1.motor)
    rec = run_session(
        SimulatedRig(leg), StateEstimator(P1.params.Ta, DT), _Constant((0.3, 40.0)), ref, n, P1.stimulation,
        motor_guard=MotorGuard(limits, DT),
    )  # fmt: skip
    s, kinds = rec.series, [e.kind for e in rec.events]
    assert "motor_slew" in kinds and "motor_speed_guard" in kinds and "angle_guard" in kinds
    rise = np.diff(np.abs(s.motor_Nm))
    assert np.all(rise <= limits.max_slew_Nm_per_s * DT + 1e-12)  # never faster than the slew limit
    assert np.max(np.abs(s.motor_Nm)) <= limits.tau_max_Nm
    fast = np.abs(np.degrees(s.omega_est)) > limits.max_speed_deg_s
    assert np.any(fast) and np.all(s.motor_Nm[fast] == 0.0)
    out = np.degrees(s.theta) < 2.0
    assert np.any(out) and np.all(s.u[out] == 0.0) and np.all(s.motor_Nm[out] == 0.0)


@pytest.mark.parametrize(
    ("cmd", "reason"),
    [((0.3, math.nan), "motor torque nan"), ((0.3, 1.0, 2.0), "not (stim, motor_Nm)"), ((1.5, 5.0), "outside [0, 1]")],
)
def test_a_bad_hybrid_command_is_a_controller_failure_with_both_actuators_off(cmd, reason):
    leg = make_hybrid_plant(P1, "exact")
    ref, n = _reference(KneeModel(P1.params), 1.0, start=0.0)
    rig = SimulatedRig(leg)
    rec = run_session(
        rig, StateEstimator(P1.params.Ta, DT), _Constant(cmd), ref, n, P1.stimulation,
        motor_guard=MotorGuard(MotorLimits.for_motor(P1.motor), DT),
    )  # fmt: skip
    assert not rec.completed and rec.stop_reason.startswith("stopped by the supervisor: controller failure")
    failure = [e for e in rec.events if e.kind == "controller_failure"]
    assert failure and reason in failure[0].detail
    # the failing sample (the first) sent nothing: the session stopped before writing it, with both off
    assert len(rec.series) == 0
    assert rig.motor_Nm == 0.0 and not rig.stimulating and rig.delivered_mA() == 0.0


def test_rig_guard_and_log_must_agree_on_the_inputs(tmp_path):
    model = KneeModel(P1.params)
    ref, n = _reference(model, 0.1)
    est = StateEstimator(P1.params.Ta, DT)
    guard = MotorGuard(MotorLimits.for_motor(P1.motor), DT)
    hybrid_rig = SimulatedRig(make_hybrid_plant(P1, "exact"))
    with pytest.raises(InputError, match="the rig has a knee motor: the session needs its motor guard"):
        run_session(hybrid_rig, est, _Constant(0.0), ref, n, P1.stimulation)
    with pytest.raises(InputError, match="a motor guard was given, but the rig has no knee motor"):
        run_session(
            SimulatedRig(make_plant(P1, "exact")), est, _Constant(0.0), ref, n, P1.stimulation, motor_guard=guard
        )
    log = SessionLog(tmp_path / "one.jsonl", {})
    with pytest.raises(InputError, match="its log needs the motor's columns"):
        run_session(hybrid_rig, est, _Constant(0.0), ref, n, P1.stimulation, motor_guard=guard, log=log)
    with pytest.raises(InputError, match="has no knee motor"):
        SimulatedRig(make_plant(P1, "exact")).write(0.1, 20.0, motor_Nm=3.0)


def test_a_one_input_session_keeps_its_log_and_csv_columns(tmp_path):
    model = KneeModel(P1.params)
    ref, n = _reference(model, 2.0)
    log = SessionLog(tmp_path / "s.jsonl", {})
    rec = run_session(
        SimulatedRig(make_plant(P1, "exact")), StateEstimator(P1.params.Ta, DT), PID.for_participant(P1), ref, n,
        P1.stimulation, log=log,
    )  # fmt: skip
    assert np.all(np.isnan(rec.series.motor_Nm)) and not rec.series.has_motor
    import json

    head = json.loads((tmp_path / "s.jsonl").read_text().splitlines()[0])
    assert tuple(head["columns"]) == STIMULATION_COLUMNS and "motor_Nm" not in head["columns"]
    back = read_log(tmp_path / "s.jsonl").series
    assert np.all(np.isnan(back.motor_Nm)) and np.array_equal(back.u, rec.series.u)
    rec.series.write_csv(tmp_path / "one.csv")
    assert "motor" not in (tmp_path / "one.csv").read_text().splitlines()[0]


@pytest.mark.parametrize("u", [np.float32(0.25), np.float64(0.25), np.array(0.25)])
def test_a_numpy_number_is_a_stimulation_command_as_it_was_before_the_motor(u):
    ref, n = _reference(KneeModel(P1.params), 0.5, start=0.0)
    rec = run_session(SimulatedRig(make_plant(P1, "exact")), StateEstimator(P1.params.Ta, DT), _Constant(u), ref, n,
                      P1.stimulation)  # fmt: skip
    assert rec.completed and not any(e.kind == "controller_failure" for e in rec.events)
    assert rec.series.u[-1] == pytest.approx(0.25) and np.all(np.isnan(rec.series.motor_Nm))
