"""The simulated leg: integration accuracy, delay, quantisation, disturbances, isometric tests, mismatch."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from fesmpc.errors import InputError
from fesmpc.model import KneeModel, load_participant
from fesmpc.plant import Disturbance, PlantConfig, SimulatedLeg, make_plant, virtual_params

DEG = math.pi / 180


def test_rk4_plant_matches_adaptive_integrator(p1):
    model = KneeModel(p1.params)
    leg = SimulatedLeg(p1.params, config=PlantConfig(fatigue=True), x0=[1.4, 0.0, 0.0, 1.0])
    u_seq = np.r_[np.full(50, 0.6), np.full(50, 0.1)]
    for u in u_seq:
        leg.write(u)
    x = np.array([1.4, 0.0, 0.0, 1.0])
    for k in range(100):  # integrate sample by sample (input held)
        x = solve_ivp(lambda t, y, k=k: model.rhs_fatigue(y, u_seq[k]), (0, 0.01), x, rtol=1e-11, atol=1e-12).y[:, -1]
    assert np.allclose(leg.x, x, rtol=1e-7, atol=1e-9)


def test_electromechanical_delay(p1):
    leg = SimulatedLeg(p1.params, config=PlantConfig(delay_s=0.03))
    a = []
    for _ in range(10):
        leg.write(1.0)
        a.append(leg.x[2])
    # 30 ms delay: no activation during the first three periods, then it rises
    assert a[0] == a[1] == a[2] == 0.0
    assert a[3] > 0.0


def test_encoder_quantisation_and_noise_are_seeded(p1):
    q = 2 * math.pi / 4000
    leg = SimulatedLeg(p1.params, config=PlantConfig(encoder_counts=4000))
    r = leg.read()
    assert abs(r.angle_rad / q - round(r.angle_rad / q)) < 1e-9
    assert abs(r.angle_rad - leg.x[0]) <= q / 2 + 1e-12
    noisy = [SimulatedLeg(p1.params, config=PlantConfig(noise_deg=0.5, seed=s)).read().angle_rad for s in (1, 1, 2)]
    assert noisy[0] == noisy[1] != noisy[2]


def test_disturbance_impulse_changes_momentum(p1):
    """A short tap changes the angular momentum by its impulse (integral of the torque)."""
    from dataclasses import replace

    params = replace(p1.params, B1=0.0, B3=0.0)  # no damping: the momentum change is the impulse alone
    pulse = Disturbance(0.5, 0.02, 10.0)
    x0 = [0.7, 0.0, 0.0, 1.0]
    with_tap = SimulatedLeg(params, dt=0.001, config=PlantConfig(substeps=2), disturbances=[pulse], x0=x0)
    without = SimulatedLeg(params, dt=0.001, config=PlantConfig(substeps=2), x0=x0)
    for _ in range(500):
        with_tap.write(0.0)
        without.write(0.0)
    reading = with_tap.read()
    assert reading.torque_Nm == 0.0
    for _ in range(20):
        with_tap.write(0.0)
        without.write(0.0)
    impulse = 10.0 * 0.02 * 2 / math.pi  # half-sine
    d_momentum = p1.params.J * (with_tap.x[1] - without.x[1])
    assert d_momentum == pytest.approx(impulse, rel=0.01)  # gravity and elasticity change little in 20 ms


def test_isometric_test_reads_muscle_torque_and_fatigue_lowers_it(p1):
    leg = make_plant(p1, "exact", fatigue=True, locked_angle=40 * DEG)
    torques = []
    for _ in range(3000):
        leg.write(0.6)
        torques.append(leg.read().torque_Nm)
        assert leg.x[0] == 40 * DEG and leg.x[1] == 0.0
    model = KneeModel(p1.params)
    peak = max(torques)
    assert peak == pytest.approx(0.6 * model.muscle_torque(40 * DEG, 0, 1.0), rel=0.02)
    # fitness follows mu' = (mu_min - mu) a / T_fat + (1 - mu)(1 - a) / T_rec at a ~ 0.6 (linear ODE)
    prm = p1.params
    rate = 0.6 / prm.T_fat + 0.4 / prm.T_rec
    mu_inf = (prm.mu_min * 0.6 / prm.T_fat + 0.4 / prm.T_rec) / rate
    mu_30 = mu_inf + (1 - mu_inf) * math.exp(-rate * 30.0)
    assert leg.x[3] == pytest.approx(mu_30, abs=3e-3)  # activation rise in the first ~0.5 s aside
    assert torques[-1] == pytest.approx(leg.x[3] * 0.6 * model.muscle_torque(40 * DEG, 0, 1.0), rel=1e-6)
    assert torques[-1] < 0.9 * peak


def test_stimulation_outside_range_is_refused(p1):
    leg = SimulatedLeg(p1.params)
    with pytest.raises(ValueError, match=r"stimulation must be in \[0, 1\], got 1.2"):
        leg.write(1.2)
    with pytest.raises(ValueError, match="stimulation must be in"):
        leg.write(float("nan"))


def test_virtual_participant_is_seeded(participant):
    a, b, c = virtual_params(participant, 3), virtual_params(participant, 3), virtual_params(participant, 4)
    assert a == b and a != c
    for name in ("J", "B3", "Ta", "Fmax", "m"):
        ratio = getattr(a, name) / getattr(participant.params, name)
        assert 0.75 < ratio < 1.25 and ratio != 1.0


def test_leg_rests_at_passive_equilibrium(p1):
    leg = SimulatedLeg(p1.params)
    for _ in range(300):
        leg.write(0.0)
    assert leg.x[0] == pytest.approx(KneeModel(p1.params).rest_angle, abs=1e-9)


@pytest.mark.parametrize("locked", [None, 40 * DEG])
def test_open_loop_simulate_equals_reading_and_writing_sample_by_sample(p1, locked):
    """``simulate`` (one compiled call, what the identification fit uses) is the session's read-then-write,
    delay, fatigue and lock included; it reads the true values (no sensor noise)."""
    u = np.random.default_rng(3).uniform(0.0, 0.7, 400)
    cfg = PlantConfig(delay_s=0.03, fatigue=True, encoder_counts=4000, torque_noise_Nm=0.5, seed=2)
    a = SimulatedLeg(p1.params, config=cfg, locked_angle=locked)
    b = SimulatedLeg(p1.params, config=cfg, locked_angle=locked)
    theta, torque = [], []
    for uk in u:
        theta.append(a.x[0])
        torque.append(a.torque())
        a.write(uk)
    th, tq = b.simulate(u)
    assert np.array_equal(th, theta) and np.array_equal(tq, torque)
    assert np.array_equal(a.x, b.x) and a.t == pytest.approx(b.t)
    if locked is not None:
        assert tq.max() > 5.0  # the muscle pulled on the locked arm
        noisy = np.array([b.read().torque_Nm for _ in range(200)])  # readings do carry the load cell's noise
        assert 0.3 < noisy.std() < 0.7
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        b.simulate(np.array([0.2, 1.5]))


@pytest.mark.parametrize("locked", [None, 1.0])
def test_a_malformed_initial_state_is_refused_naming_x0_locked_arm_or_not(locked):
    params = load_participant("P1").params
    with pytest.raises(InputError, match="`x0` must be 4 finite numbers"):
        SimulatedLeg(params, x0=[0.5], locked_angle=locked)
    with pytest.raises(InputError, match="`x0` must be 4 finite numbers"):
        SimulatedLeg(params, x0=[0.5, 0.0, math.nan, 1.0], locked_angle=locked)
