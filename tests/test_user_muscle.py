"""A user muscle model (the README's tanh example) through the solver, the NMPC and the simulated leg."""

from __future__ import annotations

import math

import numpy as np
import pytest
import sympy as sp
from scipy.integrate import solve_ivp

from fesmpc.control.gpm import GPMSolver, GradientProjection
from fesmpc.control.nmpc import NMPC
from fesmpc.control.ocp import OCP, InputBox, QuadraticCost
from fesmpc.control.reference import ReferenceSchedule, ReferenceTrajectory
from fesmpc.control.reference_nlp import IpoptOCP
from fesmpc.errors import InputError
from fesmpc.estimation import StateEstimator
from fesmpc.model import KneeModel, MuscleModel, load_participant
from fesmpc.plant import PlantConfig, SimulatedLeg
from fesmpc.runtime.loop import run_session
from fesmpc.runtime.rig import SimulatedRig


def _tanh_torque(theta, omega, a, p):  # the README's example, word for word
    return p["Fmax"] * p["r0"] * sp.tanh(p["s_k"] * a) * sp.exp(-(((theta - p["theta_opt"]) / p["w"]) ** 2))


TANH = MuscleModel("tanh_recruit", _tanh_torque, extra_params=("s_k",))
EXTRA = {"s_k": 3.0}
THETA_REF = math.radians(40.0)


@pytest.fixture(scope="module")
def setup():
    part = load_participant("P1")
    model = KneeModel(part.params, TANH, extra=EXTRA)
    a_eq, u_eq = model.equilibrium(THETA_REF)
    P = model.terminal_weight(THETA_REF, part.Q, part.R)
    return part, model, a_eq, u_eq, P


def test_equilibrium_balances_the_user_torque(setup):
    part, model, a_eq, u_eq, _ = setup
    assert 0.0 < a_eq < 1.0 and u_eq == pytest.approx(a_eq)
    assert np.allclose(model.rhs(np.array([THETA_REF, 0.0, a_eq]), u_eq), 0.0, atol=1e-9)
    # a different muscle needs a different activation than the Hill model for the same angle
    assert abs(a_eq - KneeModel(part.params).equilibrium(THETA_REF)[0]) > 1e-3


def test_solver_converges_to_ipopts_optimum(setup):
    part, model, a_eq, u_eq, P = setup
    N = 50
    xdes = np.tile([THETA_REF, 0.0, a_eq], (N + 1, 1))
    udes = np.full(N + 1, u_eq)
    x0 = np.array([math.radians(70.0), 0.0, 0.0])
    ocp = OCP(model, QuadraticCost(part.Q, part.R, P), InputBox(0.0, 1.0), N, 0.01)
    sol = GPMSolver(ocp, GradientProjection(max_iter=20_000, tol=1e-9, step="bb")).solve(x0, xdes, udes)
    ref = IpoptOCP(model, N=N, dt=0.01, Q=part.Q, R=part.R, P=P, u_min=0.0, u_max=1.0).solve(x0, xdes, udes)
    assert sol.J == pytest.approx(ref.J, rel=1e-7)
    assert np.max(np.abs(sol.u - ref.u)) < 1e-4


def test_simulated_leg_integrates_the_user_model(setup):
    part, model, *_ = setup
    x0 = [1.2, 0.0, 0.0, 1.0]
    leg = SimulatedLeg(part.params, muscle=TANH, extra=EXTRA, x0=x0)
    u_seq = np.r_[np.full(40, 0.5), np.full(40, 0.1)]
    x = np.array(x0[:3])
    for u in u_seq:
        leg.write(u)
        x = solve_ivp(lambda t, y, u=u: model.rhs(y, u), (0, 0.01), x, rtol=1e-11, atol=1e-12).y[:, -1]
    assert np.allclose(leg.x[:3], x, rtol=1e-7, atol=1e-9)


def test_simulated_leg_refuses_missing_extra_parameters():
    part = load_participant("P1")
    with pytest.raises(InputError, match=r"needs extra parameters \['s_k'\]; missing \['s_k'\]"):
        SimulatedLeg(part.params, muscle=TANH)
    with pytest.raises(InputError, match="unknown"):
        SimulatedLeg(part.params, muscle=TANH, extra={"s_k": 3.0, "s_q": 1.0})


def test_nmpc_regulates_a_leg_with_the_user_muscle(setup):
    part, model, *_ = setup
    dt, n = 0.01, 800
    ref = ReferenceTrajectory(model, ReferenceSchedule.from_degrees([(0.0, None), (0.5, 40.0)]), dt, n, 50)
    ctrl = NMPC.for_participant(part, model=model, iterations=5)
    leg = SimulatedLeg(part.params, muscle=TANH, extra=EXTRA, config=PlantConfig())
    rec = run_session(SimulatedRig(leg), StateEstimator(part.params.Ta, dt, None), ctrl, ref, n, part.stimulation)
    s = rec.series
    assert rec.completed
    steady = s.t >= 6.0
    assert np.sqrt(np.mean(np.rad2deg(s.theta[steady] - THETA_REF) ** 2)) < 0.1
