"""The knee model against the chapter's published numbers and the spec's checks."""

import numpy as np
import pytest

from fesmpc.model import LB_TO_KG, KneeModel, ModelDimensionError, UnreachableAngleError, check_derivative

DEG = np.pi / 180

A_CHAPTER = np.array([[0, 1, 0], [-41.95, -32.04, -121.46], [0, 0, -6.25]])
B_CHAPTER = np.array([0, 0, 6.25])
P_CHAPTER = np.array([[7.22, 0.102, -0.193], [0.102, 0.0710, -0.129], [-0.193, -0.129, 0.765]])


def test_linearisation_reproduces_chapter_4_19(model_p1):
    lin = model_p1.linearize(40 * DEG)
    nz = A_CHAPTER != 0
    assert np.all(np.abs(lin.A[nz] / A_CHAPTER[nz] - 1) < 1e-3)
    assert np.all(lin.A[~nz] == 0)
    assert lin.B[2, 0] == pytest.approx(6.25, rel=1e-3)
    assert lin.B[0, 0] == 0 and lin.B[1, 0] == 0


def test_care_reproduces_chapter_4_20(p1, model_p1):
    P = model_p1.terminal_weight(40 * DEG, p1.Q, p1.R)
    # to the printed precision: 3 significant digits
    for got, want in zip(P.ravel(), P_CHAPTER.ravel()):
        assert float(f"{got:.3g}") == pytest.approx(want, abs=1e-12), (got, want)
    # and it solves the Riccati equation
    lin = model_p1.linearize(40 * DEG)
    res = lin.A.T @ P + P @ lin.A - P @ lin.B @ lin.B.T @ P / p1.R + p1.Q
    assert np.abs(res).max() < 1e-9
    assert np.all(np.linalg.eigvalsh(P) > 0)


@pytest.mark.parametrize("deg, a_eq", [(20, 0.396), (40, 0.204), (60, 0.115)])
def test_equilibrium_activation(model_p1, deg, a_eq):
    a, u = model_p1.equilibrium(deg * DEG)
    assert a == pytest.approx(a_eq, abs=6e-4) and u == a
    # it is an equilibrium: zero acceleration and zero activation rate
    f = model_p1.rhs(np.array([deg * DEG, 0.0, a]), u)
    assert np.abs(f).max() < 1e-9


def test_rest_angle(model_p1):
    assert np.rad2deg(model_p1.rest_angle) == pytest.approx(89.7, abs=0.05)
    f = model_p1.rhs(np.array([model_p1.rest_angle, 0.0, 0.0]), 0.0)
    assert abs(f[1]) < 1e-9
    # stable: a small flexion produces an extending acceleration
    assert model_p1.rhs(np.array([model_p1.rest_angle + 0.01, 0.0, 0.0]), 0.0)[1] < 0


def test_load_equilibrium(p1):
    loaded = KneeModel(p1.params.with_load(15 * LB_TO_KG, 0.35))
    assert 15 * LB_TO_KG == pytest.approx(6.804, abs=1e-3)
    a, _ = loaded.equilibrium(40 * DEG)
    assert a == pytest.approx(0.625, abs=1e-3)
    assert loaded.params.inertia_total == pytest.approx(0.35 + 6.80388555 * 0.35**2)


def test_max_extension_torque(model_p1):
    assert model_p1.muscle_torque(40 * DEG, 0.0, 1.0) == pytest.approx(42.5, abs=0.05)


def test_energy_balance_of_passive_swing(p1):
    """Without damping and elasticity the passive leg conserves kinetic + gravitational energy (-m g l sin theta)."""
    from dataclasses import replace

    params = replace(p1.params, k1=0.0, B1=0.0, B3=0.0)
    model = KneeModel(params)
    x = np.array([40 * DEG, 0.0, 0.0])
    energy = lambda x: 0.5 * params.J * x[1] ** 2 - params.m * params.g * params.l * np.sin(x[0])  # noqa: E731
    e0, dt = energy(x), 1e-4
    for _ in range(20000):  # 2 s, RK4
        k1 = model.rhs(x, 0.0)
        k2 = model.rhs(x + dt / 2 * k1, 0.0)
        k3 = model.rhs(x + dt / 2 * k2, 0.0)
        k4 = model.rhs(x + dt * k3, 0.0)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert abs(energy(x) - e0) < 1e-8 * params.m * params.g * params.l
    assert abs(x[1]) > 0.1  # it did swing


def test_unreachable_angle_names_range(model_p1):
    with pytest.raises(UnreachableAngleError, match=r"cannot hold 100\.000 deg.*reachable range.*0\.00 to 89\.69 deg"):
        model_p1.equilibrium(100 * DEG)


def test_loaded_unreachable(p1):
    heavy = KneeModel(p1.params.with_load(30.0, 0.35))
    lo, hi = heavy.reachable_range
    assert lo > 0
    with pytest.raises(UnreachableAngleError, match="reachable range"):
        heavy.equilibrium(lo - 5 * DEG)
    a, _ = heavy.equilibrium(lo + 1 * DEG)
    assert 0 < a <= 1


def test_shape_errors(model_p1):
    with pytest.raises(ModelDimensionError, match=r"`x` must have shape \(3,\), got \(4,\)"):
        model_p1.rhs(np.zeros(4), 0.0)


def _random_state(rng, n):
    x = np.array([rng.uniform(0.0, 1.6), rng.uniform(-3, 3), rng.uniform(0, 1), rng.uniform(0.3, 1)])
    return x[:n]


def test_jacobians_match_finite_differences(participant, rng):
    for load in (0.0, 15 * LB_TO_KG):
        model = KneeModel(participant.params.with_load(load), tau_d=1.5 * (load > 0), mu=0.8)
        for _ in range(20):
            x, u = _random_state(rng, 3), rng.uniform(0, 1)
            A, B = model.jacobians(x, u)
            assert check_derivative(
                lambda z, model=model: model.rhs(z[:3], z[3]), np.column_stack([A, B]), np.r_[x, u]
            ).ok(1e-6)


def test_fatigue_jacobians_match_finite_differences(participant, rng):
    model = KneeModel(participant.params.with_load(15 * LB_TO_KG))
    for _ in range(20):
        x, u = _random_state(rng, 4), rng.uniform(0, 1)
        A, B = model.jacobians_fatigue(x, u)
        chk = check_derivative(lambda z: model.rhs_fatigue(z[:4], z[4]), np.column_stack([A, B]), np.r_[x, u])
        assert chk.ok(1e-6), chk.max_rel_error


def test_fatigue_dynamics(p1):
    model = KneeModel(p1.params)
    # full activation drives mu toward mu_min, rest restores it toward 1, both at the stated rates
    x = np.array([0.7, 0.0, 1.0, 1.0])
    assert model.rhs_fatigue(x, 1.0)[3] == pytest.approx((p1.params.mu_min - 1.0) / p1.params.T_fat)
    x = np.array([0.7, 0.0, 0.0, 0.5])
    assert model.rhs_fatigue(x, 0.0)[3] == pytest.approx(0.5 / p1.params.T_rec)
    assert model.rhs_fatigue(x, 0.0, fatigue=False)[3] == 0.0
    # fitness scales the muscle torque in the 4-state model
    x3 = np.array([0.7, 0.1, 0.5])
    tau_m = KneeModel(p1.params).muscle_torque(0.7, 0.1, 0.5)
    d = (
        model.rhs_fatigue(np.r_[x3, 1.0], 0.3, fatigue=False)[1]
        - model.rhs_fatigue(np.r_[x3, 0.5], 0.3, fatigue=False)[1]
    )
    assert d == pytest.approx(-0.5 * tau_m / p1.params.J)


def test_disturbance_enters_as_torque(p1):
    x = np.array([0.7, 0.2, 0.3])
    d = KneeModel(p1.params, tau_d=10.0).rhs(x, 0.3) - KneeModel(p1.params).rhs(x, 0.3)
    assert d == pytest.approx([0.0, 10.0 / p1.params.J, 0.0])


def test_derivative_checker_catches_a_wrong_jacobian(model_p1):
    x = np.array([0.7, 0.1, 0.3])
    A, _ = model_p1.jacobians(x, 0.3)
    A_bad = A.copy()
    A_bad[1, 0] *= 1.001
    fun = lambda z: model_p1.rhs(z, 0.3)  # noqa: E731
    assert check_derivative(fun, A, x).ok(1e-6)
    assert not check_derivative(fun, A_bad, x).ok(1e-6)
    # scalar function -> gradient
    g = check_derivative(lambda z: float(np.sum(z**3)), lambda z: 3 * z**2, x)
    assert g.ok(1e-8) and g.analytic.shape == (3,)
