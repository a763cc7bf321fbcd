"""The hybrid OCP (stimulation + motor torque) and its gradient-projection solver: the exact gradient against
finite differences, the optimum against IPOPT with bounds active and inactive on each input, all three step
rules, allocation-free solves, and bad input."""

from __future__ import annotations

import functools
import math
import os
import subprocess
import sys

import casadi  # noqa: F401 - the IPOPT oracle is a test dependency: missing, it is a failure, not a skip
import numpy as np
import pytest

from fesmpc.control._hybrid_target import static_split
from fesmpc.control.gpm import GradientProjection, SolveStatus
from fesmpc.control.hybrid_ocp import HybridOCP, HybridSolver
from fesmpc.control.ocp import OCPDefinitionError, QuadraticCost
from fesmpc.control.reference_hybrid import IpoptHybridOCP
from fesmpc.errors import InputError
from fesmpc.model import KneeModel, load_participant
from fesmpc.model._kernels_hill_hybrid import f4m

LOAD_KG = 6.8


def _ocp(name: str = "P1", **kw: float) -> HybridOCP:
    part = load_participant(name)
    model = KneeModel(part.params.with_load(LOAD_KG))
    P = model.terminal_weight(math.radians(40), part.Q, part.R)
    args = {"motor_weight": 0.5, "fatigue_weight": 50.0, "u_max": min(1.0, part.stimulation.u_max)} | kw
    return HybridOCP(model, part.motor, QuadraticCost(part.Q, part.R, P), **args)  # type: ignore[arg-type]


def _refs(ocp: HybridOCP, theta_deg: float, stim: float, motor: float) -> tuple[np.ndarray, np.ndarray]:
    N = ocp.N
    th = math.radians(theta_deg)
    return np.tile([th, 0.0, stim], (N + 1, 1)), np.tile([stim, motor], (N + 1, 1))


# (x0, reference angle [deg], udes): which bounds are active at the optimum is the case's name
CASES = {
    # from well below the reference: the motor's upper bound is active early, the stimulation free
    "motor-upper": (np.array([math.radians(60), 0.0, 0.05, 0.8]), 40.0, (0.3, 0.0)),
    # swinging fast into extension, fully activated: both inputs at their lower bounds early
    "both-lower": (np.array([math.radians(15), -3.0, 0.9, 0.9]), 40.0, (0.3, 0.0)),
    # falling into flexion, far below a high reference: both at their upper bounds early
    "both-upper": (np.array([math.radians(70), 2.0, 0.0, 0.9]), 30.0, (0.8, 0.0)),
    # near the reference: every input inside its box
    "interior": (np.array([math.radians(41), 0.0, 0.3, 0.9]), 40.0, (0.3, 2.0)),
}


def test_the_gradient_is_the_derivative_of_the_cost() -> None:
    ocp = _ocp()
    s = HybridSolver(ocp)
    xdes, udes = _refs(ocp, 40.0, 0.3, 0.0)
    x0 = np.array([math.radians(55), 0.0, 0.1, 0.8])
    rng = np.random.default_rng(0)
    U = np.column_stack([rng.uniform(0.0, 0.5, ocp.N), rng.uniform(-20.0, 20.0, ocp.N)])
    _, G = s.cost_and_gradient(x0, xdes, udes, U)
    fd = np.zeros_like(U)
    for k in range(ocp.N):
        for j, h in ((0, 1e-6), (1, 4e-5)):
            up, um = U.copy(), U.copy()
            up[k, j] += h
            um[k, j] -= h
            fd[k, j] = (s.cost_and_gradient(x0, xdes, udes, up)[0] - s.cost_and_gradient(x0, xdes, udes, um)[0]) / (
                2 * h
            )
    for j in range(2):  # each input's gradient, on its own scale
        assert np.max(np.abs(G[:, j] - fd[:, j])) <= 1e-6 * np.max(np.abs(fd[:, j]))


@functools.cache
def _ipopt() -> IpoptHybridOCP:
    """The IPOPT NLP of :func:`_ocp`, built once per process (its symbolic build is most of a case's time; the
    initial state and the references are its parameters)."""
    return IpoptHybridOCP(_ocp())


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("step", ["adaptive", "bb", "newton"])
def test_the_converged_solution_is_ipopts(case: str, step: str) -> None:
    ocp = _ocp()
    x0, theta, (stim, motor) = CASES[case]
    xdes, udes = _refs(ocp, theta, stim, motor)
    ref = _ipopt().solve(x0, xdes, udes)
    assert ref.success
    sol = HybridSolver(ocp, GradientProjection(max_iter=5000, tol=1e-8, step=step)).solve(x0, xdes, udes)
    assert sol.status is SolveStatus.CONVERGED
    assert sol.J == pytest.approx(ref.J, rel=1e-8)
    assert np.max(np.abs(sol.u[:, 0] - ref.u[:, 0])) < 1e-5
    assert np.max(np.abs(sol.u[:, 1] - ref.u[:, 1])) < 1e-5 * ocp.motor.tau_max_Nm
    lo, hi = ocp.actuators.lower, ocp.actuators.upper
    at_lo = np.isclose(ref.u, lo, atol=1e-7).any(axis=0)
    at_hi = np.isclose(ref.u, hi, atol=1e-7).any(axis=0)
    expected = {
        "interior": ([False, False], [False, False]),
        "motor-upper": ([False, False], [False, True]),
        "both-lower": ([True, True], [False, False]),
        "both-upper": ([False, False], [True, True]),
    }[case]
    assert (at_lo.tolist(), at_hi.tolist()) == expected


def test_the_motor_alone_tracks_when_the_stimulation_is_held_off() -> None:
    ocp = _ocp(u_max=0.0)
    x0, theta, _ = CASES["motor-upper"]
    xdes, udes = _refs(ocp, theta, 0.0, 0.0)
    sol = HybridSolver(ocp, GradientProjection(max_iter=5000, tol=1e-8, step="newton")).solve(x0, xdes, udes)
    ref = IpoptHybridOCP(ocp).solve(x0, xdes, udes)
    assert np.all(sol.u[:, 0] == 0.0)
    assert sol.J == pytest.approx(ref.J, rel=1e-8)


_ALLOCATIONS = """
import math, sys
import numpy as np
from numba.core.runtime import rtsys
sys.path.insert(0, "tests")
from test_hybrid_ocp import CASES, _ocp, _refs
from fesmpc.control.gpm import GradientProjection
from fesmpc.control.hybrid_ocp import HybridSolver
for step in ("adaptive", "bb", "newton"):
    for iterations in (3, 30):
        ocp = _ocp()
        s = HybridSolver(ocp, GradientProjection(max_iter=iterations, step=step))
        x0, theta, (stim, motor) = CASES["motor-upper"]
        xdes, udes = _refs(ocp, theta, stim, motor)
        udes_n = udes / s.scale
        U = np.ascontiguousarray(udes_n[:-1])
        s.x0_buffer[:] = x0
        s.solve_inplace(xdes, udes_n, U)
        before = rtsys.get_allocation_stats().alloc
        worse = 0
        for _ in range(5):
            d = s.solve_inplace(xdes, udes_n, U, True, False)
            worse += d[0] > d[4] + 1e-12 * abs(d[4])
        print(step, iterations, (rtsys.get_allocation_stats().alloc - before) / 5, worse)
"""


def test_a_real_time_solve_allocates_nothing_and_never_raises_the_cost() -> None:
    # numba counts its allocations only when told so at start-up: a process of its own
    env = os.environ | {"NUMBA_NRT_STATS": "1"}
    out = subprocess.run([sys.executable, "-c", _ALLOCATIONS], env=env, capture_output=True, text=True, check=True)
    rows = [line.split() for line in out.stdout.splitlines()]
    assert [r[:2] for r in rows] == [[s, i] for s in ("adaptive", "bb", "newton") for i in ("3", "30")]
    # per call, numba wraps each of the 15 array arguments on entry; the iterations allocate nothing (ten
    # times the iterations, the same count)
    assert {float(r[2]) for r in rows} == {15.0}
    assert all(r[3] == "0" for r in rows)


def test_the_split_holds_the_knee_and_its_extremes_are_all_motor_and_all_muscle() -> None:
    ocp = _ocp()
    p, th, tmax = ocp.p, math.radians(40), ocp.motor.tau_max_Nm
    for W, all_motor in ((1e-4, True), (1e4, False)):
        a, tau = static_split(th, 1.0, p, ocp.cost.R, W, 0.0, tmax, ocp.u_max)
        if all_motor:
            assert a < 1e-3 and 20.0 < tau < tmax
        else:
            assert abs(tau) < 0.05 and 0.1 < a < ocp.u_max
        # at rest the knee is in equilibrium: the muscle's torque and the motor's hold it
        omega_dot = f4m(th, 0.0, a, 1.0, a, tau, p)[1]
        assert abs(omega_dot) < 1e-9


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"motor_weight": 0.0}, "motor_weight"),
        ({"motor_weight": math.nan}, "motor_weight"),
        ({"fatigue_weight": -1.0}, "fatigue_weight"),
        ({"u_max": 1.5}, "u_max"),
        ({"horizon": 1}, "horizon"),
        ({"dt": 0.5}, "dt"),
    ],
)
def test_bad_settings_are_refused_naming_the_field(kw: dict[str, float], field: str) -> None:
    with pytest.raises(OCPDefinitionError, match=f"`{field}`"):
        _ocp(**kw)


def test_bad_references_and_states_are_refused() -> None:
    ocp = _ocp()
    s = HybridSolver(ocp)
    xdes, udes = _refs(ocp, 40.0, 0.3, 0.0)
    with pytest.raises(OCPDefinitionError, match="udes"):
        s.solve(np.array([0.7, 0.0, 0.0, 1.0]), xdes, udes[:, :1])
    with pytest.raises(OCPDefinitionError, match="x0"):
        s.solve(np.array([0.7, 0.0, math.nan, 1.0]), xdes, udes)
    with pytest.raises(InputError):
        s.solve(np.array([0.7, 0.0, 0.0, 1.0]), xdes, udes, U_init=np.full((ocp.N, 2), math.inf))
