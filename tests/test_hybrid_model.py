"""The hybrid knee (issue 21, part 1): a motor torque beside the quadriceps, in the symbolic model, its
generated kernels, the participant file's ``[motor]`` table, the actuator declaration and the simulated leg.

Physics: the motor holds the leg exactly where its torque balances gravity, load and elasticity (computed here
from the parameters, not by the model); work and energy balance with the reflected inertia and the motor's
friction; the lag is first order with its time constant. Without the motor's torque, inertia and friction the
hybrid model is the chapter's, symbolically and as simulated.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import replace
from importlib import resources

import numpy as np
import pytest
import sympy as sp

from fesmpc.errors import InputError
from fesmpc.model import SIGMOID, check_derivative, load_participant
from fesmpc.model.actuators import Actuator, Actuators, hybrid, stimulation_only
from fesmpc.model.codegen import GENERATED_HILL_HYBRID_PATH, HYBRID_VARIANTS, generate_hybrid_source
from fesmpc.model.kernels import load_kernels
from fesmpc.model.motor import MotorParams
from fesmpc.model.params import LB_TO_KG
from fesmpc.model.participants import ParticipantFileError, participant_from_dict
from fesmpc.model.symbolic import HILL, knee_dynamics
from fesmpc.plant import PlantConfig, make_plant
from fesmpc.plant.hybrid import HybridLeg, make_hybrid_plant, virtual_motor

FIFTEEN_LB = 15 * LB_TO_KG


def _holding_torque(p, theta: float) -> float:
    """Extension torque [N m] that holds the resting leg (muscle off) at ``theta``: gravity of shank and load
    plus the passive elastic moment, from the parameters' formulas (spec/model.md)."""
    gravity = (p.m * p.l + p.m_load * p.L_load) * p.g * math.cos(theta)
    elastic = -p.k1 * math.exp(-p.k2 * theta) * (theta - p.k3)
    return gravity + elastic


def _p1_file() -> dict:
    with resources.as_file(resources.files("fesmpc.model") / "data" / "P1.toml") as path:
        return tomllib.loads(path.read_text())


def test_committed_hybrid_kernels_are_up_to_date():
    assert GENERATED_HILL_HYBRID_PATH.read_text() == generate_hybrid_source(HILL), (
        "src/fesmpc/model/_kernels_hill_hybrid.py is stale: run `python -m fesmpc.model.codegen`"
    )


@pytest.mark.parametrize("fatigue_state", [False, True])
def test_without_the_motor_the_hybrid_model_is_the_chapters(fatigue_state):
    hy = knee_dynamics(fatigue_state=fatigue_state, motor=True)
    one = knee_dynamics(fatigue_state=fatigue_state)
    names = {s.name: s for s in hy.params}
    off = {hy.inputs[1]: 0, names["p_J_mot"]: 0, names["p_B_mot"]: 0}
    assert hy.states == one.states and hy.params[: len(one.params)] == one.params
    assert sp.simplify(hy.f.subs(off) - one.f) == sp.zeros(len(one.states), 1)
    # the motor's torque extends the knee (it enters as the muscle's does) through the inertia with the rotor's
    inertia = names["p_J"] + names["p_m_load"] * names["p_L_load"] ** 2 + names["p_J_mot"]
    assert sp.simplify(hy.B[1, 1] + 1 / inertia) == 0
    assert sp.simplify(hy.A[1, 1] - one.A[1, 1].subs(names["p_J"], names["p_J"] + names["p_J_mot"])
                       + names["p_B_mot"] / inertia) == 0  # fmt: skip


def _hybrid_vector(p1, motor: MotorParams, fatigue: bool = True) -> np.ndarray:
    return np.concatenate([p1.params.with_load(FIFTEEN_LB).vector(fatigue=fatigue), motor.vector()])


@pytest.mark.parametrize("suffix", list(HYBRID_VARIANTS))
def test_hybrid_jacobians_are_the_derivatives_of_the_right_hand_side(p1, rng, suffix):
    k = load_kernels(hybrid=True)
    n = 3 + HYBRID_VARIANTS[suffix][0] + HYBRID_VARIANTS[suffix][1]
    p = _hybrid_vector(p1, MotorParams(T_lag_s=0.05), fatigue=True)
    rhs, rhs_jac = getattr(k, f"rhs{suffix}"), getattr(k, f"rhs_jac{suffix}")
    lo = [0.0, -2.0, 0.0, 0.3, -30.0][:n] + [0.0, -40.0]
    hi = [1.6, 2.0, 1.0, 1.0, 30.0][:n] + [1.0, 40.0]

    def f(z: np.ndarray) -> np.ndarray:
        out = np.empty(n)
        rhs(z[:n], z[n], z[n + 1], p, out)
        return out

    for _ in range(8):
        z = rng.uniform(lo, hi)
        out, A, B = np.empty(n), np.empty((n, n)), np.empty((n, 2))
        rhs_jac(z[:n], z[n], z[n + 1], p, out, A, B)
        assert np.allclose(out, f(z), rtol=1e-13, atol=1e-13)
        assert check_derivative(f, np.column_stack([A, B]), z).ok(1e-6), suffix


@pytest.mark.parametrize("name", ["P1", "P2", "P3"])
def test_the_motor_holds_the_leg_where_its_torque_balances_gravity_load_and_elasticity(name):
    part = load_participant(name)
    theta = math.radians(40.0)
    tau = _holding_torque(part.params.with_load(FIFTEEN_LB), theta)
    # the documented default holds every built-in participant at the hybrid target with a quarter to spare
    assert 0 < tau <= 0.75 * part.motor.tau_max_Nm
    finals = {}
    for delta in (-1.0, 0.0, 1.0):
        leg = make_hybrid_plant(part, "exact", m_load=FIFTEEN_LB, x0=[theta, 0.0, 0.0, 1.0])
        for _ in range(300):  # 3 s
            leg.write((0.0, tau + delta))
        finals[delta] = leg.state[0]
    assert abs(finals[0.0] - theta) < 1e-9
    assert finals[-1.0] > theta + math.radians(1.0)  # too little torque: the leg sinks (flexes)
    assert finals[1.0] < theta - math.radians(1.0)  # too much: it rises (extends)


def test_work_and_energy_balance_with_the_reflected_inertia_and_the_motors_friction(p1):
    # no passive elasticity or damping of the leg's own, the muscle off: the kinetic energy with the rotor's
    # inertia and the potential energy of gravity change by the motor's work less its friction's loss
    p = replace(p1.params, k1=0.0, B1=0.0, B3=0.0)
    motor = MotorParams(J_reflected_kgm2=0.08, B_Nms_per_rad=0.5)
    leg = HybridLeg(p, motor, dt=0.001, config=PlantConfig(substeps=4), x0=[math.radians(70), 0.0, 0.0, 1.0])
    tau = 6.0
    states = [leg.state]
    for _ in range(2000):  # 2 s at 1 kHz
        leg.write((0.0, tau))
        states.append(leg.state)
    x = np.array(states)
    theta, omega = x[:, 0], x[:, 1]
    energy = 0.5 * (p.J + motor.J_reflected_kgm2) * omega**2 - p.m * p.g * p.l * np.sin(theta)
    power = -tau * omega - motor.B_Nms_per_rad * omega**2  # extension torque against the flexion velocity
    work = np.concatenate([[0.0], np.cumsum(0.5 * (power[1:] + power[:-1])) * 0.001])  # at every sample
    assert np.ptp(theta) > math.radians(20)  # the leg moved: the balance is not trivially 0 = 0
    error = np.max(np.abs(energy - energy[0] - work))
    assert error < 1e-4 * np.max(np.abs(work))
    # the same run with the rotor's inertia left out of the energy does not balance
    wrong = 0.5 * p.J * omega**2 - p.m * p.g * p.l * np.sin(theta)
    assert np.max(np.abs(wrong - wrong[0] - work)) > 100 * error


def test_the_motors_lag_is_first_order_and_the_stimulation_delay_is_not_the_motors(p1):
    locked = math.radians(40)
    lag = HybridLeg(p1.params, MotorParams(T_lag_s=0.05), dt=0.01, locked_angle=locked)
    lag.write((0.0, 10.0))
    assert lag.torque() == pytest.approx(10.0 * (1 - math.exp(-0.01 / 0.05)), rel=1e-6)
    for _ in range(4):  # 50 ms in all: one time constant
        lag.write((0.0, 10.0))
    assert lag.torque() == pytest.approx(10.0 * (1 - math.exp(-1.0)), rel=1e-6)
    # no lag: the command is applied at once; a 30 ms electromechanical delay holds back the muscle alone
    at_once = HybridLeg(p1.params, MotorParams(), dt=0.01, config=PlantConfig(delay_s=0.03), locked_angle=locked)
    at_once.write((0.5, 10.0))
    assert at_once.torque() == 10.0 and at_once.state[2] == 0.0  # activation still 0: the pulse is delayed
    for _ in range(3):
        at_once.write((0.5, 10.0))
    assert at_once.state[2] > 0.0 and at_once.torque() > 10.0  # the muscle now adds its torque on the load cell


def test_with_the_motor_off_the_hybrid_leg_is_the_one_input_leg(p1):
    zero = MotorParams(J_reflected_kgm2=0.0, B_Nms_per_rad=0.0)
    u = 0.3 + 0.2 * np.sin(np.arange(300) / 20.0)
    one = make_plant(p1, "virtual", seed=3, m_load=FIFTEEN_LB)
    theta_one, _ = one.simulate(u)
    two = HybridLeg(one.params, zero, config=one.config, fatigue_slow=0.25)
    theta_two, _ = two.simulate(u)
    assert np.allclose(theta_two, theta_one, rtol=0, atol=1e-12)
    assert np.allclose(two.state[:4], one.state, rtol=0, atol=1e-12) and two.state[4] == 0.0


def test_a_user_muscle_gets_a_hybrid_leg(p1, tmp_path, monkeypatch):
    monkeypatch.setenv("FESMPC_CACHE_DIR", str(tmp_path))
    theta = math.radians(40)
    leg = HybridLeg(p1.params, MotorParams(), muscle=SIGMOID, extra={"s_k": 6.0, "s_a": 0.4}, x0=[theta, 0, 0, 1])
    tau = _holding_torque(p1.params, theta)  # the sigmoid recruits nothing at zero activation
    for _ in range(200):
        leg.write((0.0, tau))
    assert abs(leg.state[0] - theta) < 1e-9
    assert list(tmp_path.glob("fesmpc_kernels_sigmoid_hybrid_*.py"))


def test_commands_outside_an_inputs_bounds_are_refused_by_name(p1):
    leg = make_hybrid_plant(p1, "exact")
    for bad, field, allowed in (
        ((0.5, 41.0), "motor_Nm", "[-40, 40] N m"),
        ((0.5, math.nan), "motor_Nm", "[-40, 40] N m"),
        ((1.2, 0.0), "stim", "[0, 1] -"),
        ((-0.1, 0.0), "stim", "[0, 1] -"),
    ):
        with pytest.raises(InputError, match=rf"`{field}` must be in {re.escape(allowed)}"):
            leg.write(bad)
    with pytest.raises(InputError, match=r"needs 2 value\(s\) \(stim, motor_Nm\), got 3"):
        leg.write((0.1, 0.0, 0.0))
    assert leg.t == 0.0  # nothing was applied
    with pytest.raises(InputError, match=r"MotorParams.B_Nms_per_rad must be in \[0, 50\]"):
        MotorParams(B_Nms_per_rad=-1.0)
    with pytest.raises(InputError, match=r"MotorParams.T_lag_s must be 0 \(no lag\) or in \[0.001, 0.5\] s"):
        MotorParams(T_lag_s=1e-4)


def test_the_participant_files_motor_table_is_checked_field_by_field():
    data = _p1_file()
    assert participant_from_dict(data).motor == MotorParams()  # no table: the documented defaults
    given = participant_from_dict({**data, "motor": {"tau_max_Nm": 25, "T_lag_s": 0.02}}).motor
    assert given == MotorParams(tau_max_Nm=25.0, T_lag_s=0.02)
    for table, message in (
        ({"tau_max_Nm": 0}, r"field `motor.tau_max_Nm`: Input should be greater than 0"),
        ({"B_Nms_per_rad": math.nan}, r"field `motor.B_Nms_per_rad`: Input should be a finite number"),
        ({"T_lag_s": 0.0005}, r"field `motor.T_lag_s`: must be 0 \(no lag\) or in \[0.001, 0.5\] s"),
        ({"gear": 50}, r"field `motor.gear`: unknown key"),
    ):
        with pytest.raises(ParticipantFileError, match=message):
            participant_from_dict({**data, "motor": table}, "p.toml")


def test_the_virtual_machines_motor_is_perturbed_from_its_own_stream(p1):
    lagged = replace(p1, motor=MotorParams(T_lag_s=0.02))
    a, b = virtual_motor(lagged, 4), virtual_motor(lagged, 4)
    assert a == b and a != virtual_motor(lagged, 5)  # seeded
    spread = p1.virtual.param_spread
    for name in ("B_Nms_per_rad", "T_lag_s"):
        rel = getattr(a, name) / getattr(lagged.motor, name) - 1.0
        assert 0 < abs(rel) <= 2 * spread, name
    assert a.tau_max_Nm == lagged.motor.tau_max_Nm and a.J_reflected_kgm2 == lagged.motor.J_reflected_kgm2
    assert virtual_motor(p1, 4).T_lag_s == 0.0  # no lag stays none
    # the leg is the one-input virtual plant's, the same seed giving the same errors
    hy = make_hybrid_plant(p1, "virtual", seed=4, m_load=FIFTEEN_LB)
    assert hy.params == make_plant(p1, "virtual", seed=4, m_load=FIFTEEN_LB).params and hy.motor == virtual_motor(p1, 4)
    assert make_hybrid_plant(p1, "exact").motor == p1.motor


def test_actuators_are_declared_inputs_with_bounds_and_safe_values():
    two = hybrid(MotorParams(tau_max_Nm=30.0), u_max=0.8)
    assert two.names == ("stim", "motor_Nm") and two.size == 2 and two.index("motor_Nm") == 1
    assert two.lower.tolist() == [0.0, -30.0] and two.upper.tolist() == [0.8, 30.0] and two.safe.tolist() == [0, 0]
    assert two.project(np.array([[1.0, -50.0], [0.2, 5.0]])).tolist() == [[0.8, -30.0], [0.2, 5.0]]
    assert stimulation_only().names == ("stim",)
    # one more input is a declaration (a hamstrings channel)
    three = Actuators((*two.inputs, Actuator("stim_ham", "-", 0.0, 1.0)))
    assert three.check([0.1, 2.0, 0.3]).tolist() == [0.1, 2.0, 0.3]
    with pytest.raises(InputError, match="no actuator 'motor' \\(the inputs are stim, motor_Nm\\)"):
        two.index("motor")
    with pytest.raises(InputError, match="unique names"):
        Actuators((two.inputs[0], two.inputs[0]))
    with pytest.raises(InputError, match="safe value 1.0 outside \\[-1.0, 0.5\\]"):
        Actuator("x", "-", -1.0, 0.5, safe=1.0)
