"""Tests of the CasADi + IPOPT reference solver of the discrete NMPC problem."""

from __future__ import annotations

import importlib.util
import sys

import numpy as np
import pytest

from fesmpc.control import reference_nlp
from fesmpc.control.reference_nlp import IpoptOCP, NLPSolution, casadi_rhs
from fesmpc.model import KneeModel, check_derivative, load_participant

N, DT = 50, 0.01
THETA_REF = np.deg2rad(40.0)


# ------------------------------------------------------------------------------- independent NumPy J
def heun_np(model: KneeModel, x: np.ndarray, u: float, dt: float) -> np.ndarray:
    k1 = model.rhs(x, u)
    return x + dt / 2 * (k1 + model.rhs(x + dt * k1, u))


def cost_np(model, x0, xdes, udes, u, Q, R, P, dt=DT) -> float:
    """The discrete J of spec/nmpc.md, written directly with KneeModel.rhs."""

    def stage(x, uk, k):
        e = x - xdes[k]
        return e @ Q @ e + R * (uk - udes[k]) ** 2

    x = np.asarray(x0, dtype=float)
    J = 0.0
    for k in range(len(u)):
        xn = heun_np(model, x, u[k], dt)
        J += dt / 2 * (stage(x, u[k], k) + stage(xn, u[k], k + 1))
        x = xn
    e = x - xdes[len(u)]
    return float(J + e @ P @ e)


# ------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def p1():
    part = load_participant("P1")
    model = KneeModel(part.params)
    a_eq, _ = model.equilibrium(THETA_REF)
    P = model.terminal_weight(THETA_REF, part.Q, part.R)
    xdes = np.tile([THETA_REF, 0.0, a_eq], (N + 1, 1))
    udes = np.full(N + 1, a_eq)
    return dict(model=model, Q=part.Q, R=part.R, P=P, a_eq=a_eq, xdes=xdes, udes=udes)


@pytest.fixture(scope="module")
def ocp_full(p1):
    return IpoptOCP(p1["model"], N=N, dt=DT, Q=p1["Q"], R=p1["R"], P=p1["P"], u_min=0.0, u_max=1.0)


@pytest.fixture(scope="module")
def ocp_capped(p1):
    return IpoptOCP(p1["model"], N=N, dt=DT, Q=p1["Q"], R=p1["R"], P=p1["P"], u_min=0.0, u_max=0.3)


def _cost_of(p1, x0):
    return lambda u: cost_np(p1["model"], x0, p1["xdes"], p1["udes"], u, p1["Q"], p1["R"], p1["P"])


def _check_kkt(p1, ocp: IpoptOCP, sol: NLPSolution, x0, *, act_tol=1e-6, grad_tol=1e-8):
    """First-order optimality of ``sol.u`` for the NumPy J, with finite-difference gradients.

    An interior-point solution sits about mu / |multiplier| inside an active bound (up to ~2e-7 here, for
    weakly active stages), hence ``act_tol``. Returns the masks (interior, at lower bound, at upper bound).
    """
    chk = check_derivative(_cost_of(p1, x0), -sol.lam_x, sol.u, step=1e-5)
    g = chk.numeric
    at_lo = sol.u <= ocp.u_min + act_tol
    at_hi = sol.u >= ocp.u_max - act_tol
    inside = ~(at_lo | at_hi)
    assert np.all(np.abs(g[inside]) < grad_tol), np.abs(g[inside]).max()
    assert np.all(g[at_lo] > -grad_tol), g[at_lo].min()  # raising u would not lower J
    assert np.all(g[at_hi] < grad_tol), g[at_hi].max()  # lowering u would not lower J
    # IPOPT's bound multipliers are the negative gradient (grad J + lam_x = 0).
    assert np.max(np.abs(g + sol.lam_x)) < grad_tol
    return inside, at_lo, at_hi


# ------------------------------------------------------------------------------- (1) the model
@pytest.mark.parametrize("name", ["P1", "P2", "P3"])
def test_casadi_rhs_matches_knee_model(name):
    model = KneeModel(load_participant(name).params)
    f = casadi_rhs(model)
    rng = np.random.default_rng(1)
    for _ in range(50):
        x = np.array([rng.uniform(0.0, np.pi), rng.uniform(-6.0, 6.0), rng.uniform(0.0, 1.0)])
        u = rng.uniform(0.0, 1.0)
        got = np.asarray(f(x, u), dtype=float).reshape(-1)
        want = model.rhs(x, u)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_casadi_rhs_with_load_and_disturbance():
    part = load_participant("P2")
    model = KneeModel(part.params.with_load(2.0), mu=0.7, tau_d=1.5)
    f = casadi_rhs(model)
    x, u = np.array([0.9, -1.2, 0.4]), 0.55
    np.testing.assert_allclose(np.asarray(f(x, u)).reshape(-1), model.rhs(x, u), rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------------------- (2) the cost
def test_cost_matches_numpy_definition(p1, ocp_full):
    rng = np.random.default_rng(2)
    for _ in range(5):
        x0 = np.array([rng.uniform(0.3, 1.6), rng.uniform(-2.0, 2.0), rng.uniform(0.0, 1.0)])
        # time-varying references over the horizon
        xdes = np.column_stack(
            [rng.uniform(0.5, 1.2, N + 1), rng.uniform(-0.5, 0.5, N + 1), rng.uniform(0.1, 0.3, N + 1)]
        )
        udes = rng.uniform(0.1, 0.3, N + 1)
        u = rng.uniform(-0.1, 1.1, N)  # outside the bounds too: J is defined there
        want = cost_np(p1["model"], x0, xdes, udes, u, p1["Q"], p1["R"], p1["P"])
        got = ocp_full.cost(x0, xdes, udes, u)
        assert abs(got - want) <= 1e-10 * abs(want)


def test_simulate_matches_numpy_heun(p1, ocp_full):
    rng = np.random.default_rng(3)
    x0, u = np.array([1.5, 0.0, 0.0]), rng.uniform(0.0, 1.0, N)
    X = ocp_full.simulate(x0, u)
    x = x0
    for k in range(N):
        x = heun_np(p1["model"], x, u[k], DT)
        np.testing.assert_allclose(X[k + 1], x, rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------------------- (3) optimality
def test_kkt_active_upper_bound(p1, ocp_capped):
    x0 = np.array([np.pi / 2, 0.0, 0.0])
    sol = ocp_capped.solve(x0, p1["xdes"], p1["udes"])
    assert sol.success, sol.status
    inside, at_lo, at_hi = _check_kkt(p1, ocp_capped, sol, x0)
    assert at_hi.sum() >= 5 and at_hi[0]  # the stimulation saturates at the start of the rise
    assert inside.sum() >= 10
    # The reported J is the NumPy J of the reported u, and x is its trajectory.
    assert sol.J == pytest.approx(_cost_of(p1, x0)(sol.u), rel=1e-10)
    assert sol.x.shape == (N + 1, 3) and np.allclose(sol.x[0], x0)
    assert np.all((sol.u >= 0.0) & (sol.u <= 0.3))


def test_kkt_both_bounds_active(p1, ocp_full):
    x0 = np.array([np.pi / 2, 0.0, 0.0])
    sol = ocp_full.solve(x0, p1["xdes"], p1["udes"])
    assert sol.success, sol.status
    inside, at_lo, at_hi = _check_kkt(p1, ocp_full, sol, x0)
    assert at_hi.any() and at_lo.any() and inside.any()


def test_kkt_inactive_bounds(p1, ocp_full):
    x0 = np.array([THETA_REF + np.deg2rad(3.0), 0.0, p1["a_eq"]])
    sol = ocp_full.solve(x0, p1["xdes"], p1["udes"])
    assert sol.success, sol.status
    inside, _, _ = _check_kkt(p1, ocp_full, sol, x0)
    assert inside.all()


def test_multiple_shooting_same_optimum(p1, ocp_capped):
    x0 = np.array([np.pi / 2, 0.0, 0.0])
    ms = IpoptOCP(p1["model"], N=N, dt=DT, Q=p1["Q"], R=p1["R"], P=p1["P"], u_max=0.3, formulation="multiple")
    a = ocp_capped.solve(x0, p1["xdes"], p1["udes"])
    b = ms.solve(x0, p1["xdes"], p1["udes"])
    assert a.success and b.success
    assert b.J == pytest.approx(a.J, rel=1e-10)
    np.testing.assert_allclose(b.u, a.u, atol=1e-5)
    _check_kkt(p1, ms, b, x0)


def test_warm_start_reproduces_optimum(p1, ocp_full):
    x0 = np.array([np.pi / 2, 0.0, 0.0])
    ocp_full.reset_warm_start()
    cold = ocp_full.solve(x0, p1["xdes"], p1["udes"])
    assert not cold.warm_started
    # Next control step: shifted inputs, state one step later.
    x1 = cold.x[1]
    u_shift = np.concatenate([cold.u[1:], cold.u[-1:]])
    warm = ocp_full.solve(x1, p1["xdes"], p1["udes"], u_init=u_shift)
    ref = ocp_full.solve(x1, p1["xdes"], p1["udes"])  # cold solve of the same problem
    assert warm.warm_started and warm.success and ref.success
    assert warm.iterations < ref.iterations
    assert warm.J == pytest.approx(ref.J, rel=1e-10)
    np.testing.assert_allclose(warm.u, ref.u, atol=1e-5)
    primal = ocp_full.solve(x1, p1["xdes"], p1["udes"], u_init=u_shift, warm_multipliers=False)
    assert not primal.warm_started and primal.J == pytest.approx(ref.J, rel=1e-10)


# ------------------------------------------------------------------------------- validation
def test_shape_errors(p1, ocp_full):
    x0 = np.array([1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"`xdes` must have shape \(51, 3\), got \(50, 3\)"):
        ocp_full.solve(x0, p1["xdes"][:-1], p1["udes"])
    with pytest.raises(ValueError, match=r"`udes` must have shape \(51,\), got \(50,\)"):
        ocp_full.cost(x0, p1["xdes"], p1["udes"][:-1], np.zeros(N))
    with pytest.raises(ValueError, match=r"`x0` must have shape \(3,\), got \(4,\)"):
        ocp_full.solve(np.zeros(4), p1["xdes"], p1["udes"])
    with pytest.raises(ValueError, match=r"`u_init` must have shape \(50,\), got \(49,\)"):
        ocp_full.solve(x0, p1["xdes"], p1["udes"], u_init=np.zeros(49))
    with pytest.raises(ValueError, match=r"`u` must have shape \(50,\)"):
        ocp_full.cost(x0, p1["xdes"], p1["udes"], np.zeros((50, 1)))


def test_constructor_errors(p1):
    kw = dict(Q=p1["Q"], R=p1["R"], P=p1["P"])
    with pytest.raises(ValueError, match=r"`Q` must have shape \(3, 3\), got \(3,\)"):
        IpoptOCP(p1["model"], Q=np.ones(3), R=1.0, P=p1["P"])
    with pytest.raises(ValueError, match="u_min < u_max"):
        IpoptOCP(p1["model"], u_min=0.5, u_max=0.5, **kw)
    with pytest.raises(ValueError, match="`N` must be a positive integer"):
        IpoptOCP(p1["model"], N=0, **kw)
    with pytest.raises(ValueError, match="`formulation`"):
        IpoptOCP(p1["model"], formulation="collocation", **kw)


def test_missing_casadi(p1, monkeypatch):
    # The module imports without CasADi ...
    name = "fesmpc.control._reference_nlp_nocasadi"
    monkeypatch.setitem(sys.modules, "casadi", None)
    spec = importlib.util.spec_from_file_location(name, reference_nlp.__file__)
    mod = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, name, mod)
    spec.loader.exec_module(mod)
    assert mod.ca is None
    # ... and the solver says what to install.
    with pytest.raises(ImportError, match=r"pip install 'fesmpc\[bench\]'"):
        mod.IpoptOCP(p1["model"], Q=p1["Q"], R=p1["R"], P=p1["P"])
