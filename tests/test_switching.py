"""Fatigue-based switching between the quadriceps and the knee motor (issue 21, part 2): the law's hysteresis,
dwell and cross-fade, and on the simulated hybrid leg holding 40 deg with 15 lb while the muscle tires: PID
on FES alone loses the angle, switching to the motor and back holds it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fesmpc.control.base import InvalidEstimateError
from fesmpc.control.pid import PID
from fesmpc.control.reference import ReferenceSchedule, ReferenceTrajectory
from fesmpc.control.switching import Switcher, SwitchingController, SwitchingLaw, holding_stimulation
from fesmpc.errors import InputError
from fesmpc.estimation import DisturbanceEKF
from fesmpc.estimation.derivative import InvalidMeasurementError
from fesmpc.model import KneeModel, load_participant
from fesmpc.model.actuators import hybrid, stimulation_only
from fesmpc.model.params import LB_TO_KG
from fesmpc.plant.hybrid import make_hybrid_plant

DT = 0.01
LOAD = 15 * LB_TO_KG


def test_the_law_hands_over_with_hysteresis_and_not_before_the_dwell():
    sw = Switcher(SwitchingLaw(to_motor_below=0.6, to_fes_above=0.9, min_dwell_s=1.0, crossfade_s=0.0), DT)
    shares = [sw.update(f, k) for k, f in enumerate([0.7, 0.61, 0.59, 0.95, 0.95])]
    assert shares == [0.0, 0.0, 1.0, 1.0, 1.0]  # below 0.6: motor; the dwell holds it despite 0.95
    assert [(h.k, h.to) for h in sw.handovers] == [(2, "motor")]
    # inside the band nothing happens, in either state
    for k in range(3, 200):
        sw.update(0.75, k)
    assert sw.active == "motor" and len(sw.handovers) == 1
    assert sw.update(0.91, 200) == 0.0 and sw.handovers[-1].to == "fes"
    sw.reset()
    assert sw.active == "fes" and sw.handovers == []


def test_a_handover_is_a_linear_crossfade_over_its_duration():
    law = SwitchingLaw(crossfade_s=0.5)
    sw = Switcher(law, DT)
    sw.update(0.5, 0)
    ramp = [sw.update(0.5, k) for k in range(0, 60)]
    assert ramp[0] == pytest.approx(1 / 50) and ramp[24] == pytest.approx(0.5) and ramp[49:] == [1.0] * 11
    assert np.all(np.diff(ramp) >= 0)


def test_the_law_refuses_impossible_settings_and_a_failed_estimate():
    for kw, message in (
        ({"to_motor_below": 0.8, "to_fes_above": 0.7}, r"to_fes_above must be in \(to_motor_below=0.8, 1\]"),
        ({"to_motor_below": 0.0}, r"to_motor_below must be in \(0, 1\)"),
        ({"crossfade_s": 2.0, "min_dwell_s": 1.0}, r"min_dwell_s must be in \[crossfade_s=2.0, 3600\] s"),
        ({"crossfade_s": math.nan}, r"crossfade_s must be a finite number"),
    ):
        with pytest.raises(InputError, match=message):
            SwitchingLaw(**kw)
    with pytest.raises(InvalidEstimateError, match="finite fitness estimate, got nan"):
        Switcher().update(math.nan, 0)


class _TrueFitness:
    """The simulated leg's own fitness (the exact plant's observer would estimate it)."""

    def __init__(self, leg) -> None:
        self.leg = leg

    @property
    def fitness(self) -> float:
        return float(self.leg.state[3])


def _hold(part, controller_for, seconds: float):
    leg = make_hybrid_plant(part, "exact", m_load=LOAD, fatigue=True)
    model = KneeModel(part.params.with_load(LOAD))
    n = int(seconds / DT)
    ref = ReferenceTrajectory(model, ReferenceSchedule.from_degrees([(0.0, None), (1.0, 40.0)]), DT, n, horizon=0)
    ctrl = controller_for(leg)
    ctrl.set_reference(ref)
    ctrl.reset()
    theta, cmds = np.empty(n), np.empty((n, 2))
    for k in range(n):
        x = leg.state[:3]
        cmd = np.atleast_1d(ctrl.step(x, k))
        cmd = np.append(cmd, 0.0) if cmd.size == 1 else cmd
        theta[k], cmds[k] = x[0], cmd
        leg.write(cmd)
    return ref, theta, cmds, ctrl


@pytest.mark.parametrize("name", ["P1", "P2", "P3"])
def test_switching_holds_the_angle_where_fes_alone_loses_it(name):
    part = load_participant(name)
    seconds = 240.0
    ref, theta, _, _ = _hold(part, lambda leg: PID.for_participant(part), seconds)
    err = np.degrees(theta - ref.theta[: len(theta)])
    late = slice(int(200 / DT), None)
    assert np.sqrt(np.mean(err[late] ** 2)) > 5.0  # the tired muscle cannot hold 40 deg with 15 lb

    model = KneeModel(part.params.with_load(LOAD))

    def switching(leg):
        fitness = _TrueFitness(leg)
        fes = PID.for_participant(part, feedforward=holding_stimulation(model, fitness, part.stimulation.u_max))
        return SwitchingController(fes, PID.for_motor(part.motor, model), fitness, hybrid(part.motor), part.params.Ta)

    ref, theta, cmds, ctrl = _hold(part, switching, seconds)
    err = np.degrees(theta - ref.theta[: len(theta)])
    hand = ctrl.switcher.handovers
    assert [h.to for h in hand][:3] == ["motor", "fes", "motor"]  # the muscle rested and took the leg back
    assert hand[0].fitness < 0.75 and hand[1].fitness > 0.95
    assert hand[1].t_s - hand[0].t_s == pytest.approx(80.0, rel=0.05)  # T_rec ln 5: the documented estimate
    # steady: every 10 s window from 5 s on holds the angle within 1 deg RMS, hand-overs included
    for start in np.arange(5.0, seconds - 10.0, 10.0):
        w = slice(int(start / DT), int((start + 10.0) / DT))
        assert np.sqrt(np.mean(err[w] ** 2)) < 1.0, start
    # a hand-over does not drop the leg: the motor takes up what the muscle lets go as its activation lets go
    for h in hand:
        w = slice(h.k, h.k + int(2.0 / DT))
        assert np.max(np.abs(err[w])) < 0.5, h
    # while the motor holds, the muscle gets no stimulation (it recovers), and the torque stays in its box
    motor_only = slice(hand[0].k + 60, hand[1].k)
    assert np.all(cmds[motor_only, 0] == 0.0) and np.all(np.abs(cmds[:, 1]) <= part.motor.tau_max_Nm)
    assert np.all(cmds[hand[1].k + 300 : hand[2].k, 1] == 0.0)  # back on FES, the motor lets go within 3 s


def test_a_switching_controller_needs_the_hybrid_actuators(p1):
    with pytest.raises(InputError, match=r"switching needs the actuators \(stim, motor_Nm\), got \('stim',\)"):
        SwitchingController(
            PID.for_participant(p1), PID.for_motor(p1.motor, KneeModel(p1.params)), _TrueFitness(None),
            stimulation_only(), 0.16,
        )  # fmt: skip


def _hold_observed(part, seconds: float, *, motor_known: bool):
    """Switching on the fatigue observer's fitness (the session's estimate, not the leg's): the EKF measures
    the angle, with the stimulation and (``motor_known``) the motor torque held as known inputs, on the knee
    with the motor attached."""
    leg = make_hybrid_plant(part, "exact", m_load=LOAD, fatigue=True)
    loaded = part.params.with_load(LOAD)
    model = KneeModel(loaded)
    ekf = DisturbanceEKF.for_participant(part, KneeModel(part.motor.attached(loaded)), DT, "fatigue")
    fes = PID.for_participant(part, feedforward=holding_stimulation(model, ekf, part.stimulation.u_max))
    ctrl = SwitchingController(fes, PID.for_motor(part.motor, model), ekf, hybrid(part.motor), part.params.Ta)
    n = int(seconds / DT)
    ref = ReferenceTrajectory(model, ReferenceSchedule.from_degrees([(0.0, None), (1.0, 40.0)]), DT, n, horizon=0)
    ctrl.set_reference(ref)
    ctrl.reset()
    theta, mu_true, mu_est = np.empty(n), np.empty(n), np.empty(n)
    cmd = np.zeros(2)
    for k in range(n):
        r = leg.read()
        x = ekf.update(r.angle_rad, cmd[0], r.torque_Nm, motor_Nm=cmd[1] if motor_known else 0.0)
        cmd = np.atleast_1d(ctrl.step(x, k)).astype(float)
        theta[k], mu_true[k], mu_est[k] = leg.state[0], leg.state[3], ekf.fitness
        leg.write(cmd)
    err = np.degrees(theta - ref.theta[:n])
    return err, mu_true, mu_est, ctrl.switcher.handovers


@pytest.mark.parametrize("name", ["P1", "P2", "P3"])
def test_switching_on_the_fatigue_observer_holds_the_angle_as_on_the_true_fitness(name):
    part = load_participant(name)
    seconds = 240.0
    err, mu_true, mu_est, hand = _hold_observed(part, seconds, motor_known=True)
    settled = slice(int(10.0 / DT), None)
    # with the motor's torque a known input, the knee with the motor attached is the hybrid leg: the estimate
    # is the leg's fitness, within the filter's own error
    assert np.max(np.abs(mu_est[settled] - mu_true[settled])) < 0.002
    assert [h.to for h in hand][:3] == ["motor", "fes", "motor"]
    assert hand[1].t_s - hand[0].t_s == pytest.approx(80.0, rel=0.05)  # T_rec ln 5, as on the true fitness
    for start in np.arange(5.0, seconds - 10.0, 10.0):
        w = slice(int(start / DT), int((start + 10.0) / DT))
        assert np.sqrt(np.mean(err[w] ** 2)) < 1.0, start
    for h in hand:
        assert np.max(np.abs(err[h.k : h.k + int(2.0 / DT)])) < 0.5, h

    # the same observer blind to the motor takes its torque for the muscle's (a rested muscle too soon):
    # the estimate goes wrong and the hand-over back to stimulation comes late
    _, mu_true_b, mu_est_b, hand_b = _hold_observed(part, seconds, motor_known=False)
    assert np.max(np.abs(mu_est_b[settled] - mu_true_b[settled])) > 0.05
    assert hand_b[1].t_s - hand_b[0].t_s > 1.1 * 80.0


def test_the_observer_refuses_a_motor_torque_that_is_not_a_number(p1):
    ekf = DisturbanceEKF.for_participant(p1, KneeModel(p1.motor.attached(p1.params)), DT, "fatigue")
    ekf.update(1.0, 0.0)
    with pytest.raises(InvalidMeasurementError, match="motor torque held must be finite, got nan"):
        ekf.update(1.0, 0.0, motor_Nm=math.nan)
    with pytest.raises(InvalidMeasurementError, match="motor torque held must be finite, got inf"):
        ekf.invalidate(0.0, motor_Nm=math.inf)


def test_the_motor_attached_adds_its_rotor_and_friction_to_the_shank(p1):
    attached = p1.motor.attached(p1.params)
    assert attached.J == pytest.approx(p1.params.J + p1.motor.J_reflected_kgm2)
    assert attached.B3 == pytest.approx(p1.params.B3 + p1.motor.B_Nms_per_rad)
    assert attached.Fmax == p1.params.Fmax and attached.m_load == p1.params.m_load
