"""The gradient-projection solver: exact gradient, optimality against IPOPT, projection, monotonicity."""

import math

import numpy as np
import pytest

from fesmpc.control.gpm import GPMSolver, GradientProjection, SolveStatus, solve_ocp
from fesmpc.control.ocp import OCP, InputBox, OCPDefinitionError, QuadraticCost
from fesmpc.model import KneeModel, check_derivative, load_participant

DEG = math.pi / 180


def _ocp(part, theta_ref=40 * DEG, bounds=None, N=50, dt=0.01):
    bounds = InputBox() if bounds is None else bounds
    model = KneeModel(part.params)
    P = model.terminal_weight(theta_ref, part.Q, part.R)
    return OCP(model, QuadraticCost(part.Q, part.R, P), bounds, N, dt)


def _refs(model, theta_ref, N, varying=False):
    angles = np.full(N + 1, theta_ref)
    if varying:  # per-stage references: a step in the middle of the horizon
        angles[N // 2 :] = theta_ref - 10 * DEG
    a = np.array([model.equilibrium(t)[0] for t in angles])
    return np.column_stack([angles, np.zeros(N + 1), a]), a


def _numpy_cost(model, x0, u, xdes, udes, Q, R, P, dt):
    """Independent evaluation of the discrete J of spec/nmpc.md."""
    x = np.array(x0, dtype=float)
    J = 0.0
    l = lambda x, u, k: (x - xdes[k]) @ Q @ (x - xdes[k]) + R * (u - udes[k]) ** 2  # noqa: E731
    for k, uk in enumerate(u):
        f1 = model.rhs(x, uk)
        xn = x + dt / 2 * (f1 + model.rhs(x + dt * f1, uk))
        J += dt / 2 * (l(x, uk, k) + l(xn, uk, k + 1))
        x = xn
    return J + (x - xdes[-1]) @ P @ (x - xdes[-1])


@pytest.mark.parametrize("varying", [False, True])
def test_gradient_matches_finite_differences(participant, rng, varying):
    ocp = _ocp(participant)
    solver = GPMSolver(ocp)
    xdes, udes = _refs(ocp.model, 40 * DEG, ocp.N, varying)
    for _ in range(3):
        x0 = np.array([rng.uniform(0.3, 1.5), rng.uniform(-1, 1), rng.uniform(0, 0.6)])
        u = rng.uniform(0, 1, ocp.N)
        J, g = solver.cost_and_gradient(x0, xdes, udes, u)
        assert J == pytest.approx(
            _numpy_cost(ocp.model, x0, u, xdes, udes, ocp.cost.Q, ocp.cost.R, ocp.cost.P, ocp.dt), rel=1e-12
        )
        chk = check_derivative(lambda v, x0=x0: solver.cost_and_gradient(x0, xdes, udes, v)[0], g, u, step=1e-4)
        assert chk.max_rel_error < 1e-6, chk.max_rel_error


CASES = [
    # (theta0 [deg], omega0, a0, reference [deg], upper bound)  -> bound active / inactive
    (89.7, 0.0, 0.0, 40, 1.0),  # from rest: saturates at the lower bound later in the horizon
    (89.7, 0.0, 0.0, 40, 0.3),  # upper bound active for many stages
    (43.0, 0.2, 0.21, 40, 1.0),  # near the reference: interior
    (30.0, -0.5, 0.5, 60, 1.0),  # letting the leg fall: lower bound active
]


@pytest.fixture(scope="module")
def ipopt_case():
    """A case's OCP, references, initial state, IPOPT problem and IPOPT's solution, built and solved once for
    the module: the three step rules are each checked against the same reference solution of the same case."""
    from fesmpc.control.reference_nlp import IpoptOCP

    p1 = load_participant("P1")
    solved = {}

    def get(case):
        if case not in solved:
            th0, om0, a0, ref, umax = case
            ocp = _ocp(p1, ref * DEG, InputBox(0.0, umax))
            xdes, udes = _refs(ocp.model, ref * DEG, ocp.N)
            x0 = np.array([th0 * DEG, om0, a0])
            ip = IpoptOCP(
                ocp.model, N=ocp.N, dt=ocp.dt, Q=ocp.cost.Q, R=ocp.cost.R, P=ocp.cost.P, u_min=0.0, u_max=umax
            )
            solved[case] = (ocp, xdes, udes, x0, ip, ip.solve(x0, xdes, udes))
        ocp, xdes, udes, x0, ip, ref_sol = solved[case]
        return ocp, xdes.copy(), udes.copy(), x0.copy(), ip, ref_sol

    return get


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("step", ["bb", "adaptive", "newton"])
def test_converged_solution_equals_ipopt(ipopt_case, case, step):
    from fesmpc.control.reference_nlp import IpoptOCP

    umax = case[4]
    ocp, xdes, udes, x0, ip, ref_sol = ipopt_case(case)
    assert ref_sol.success
    max_iter = {"bb": 3000, "adaptive": 40000, "newton": 200}[step]
    sol = solve_ocp(ocp, x0, xdes, udes, options=GradientProjection(max_iter=max_iter, tol=1e-9, step=step))
    assert sol.J == pytest.approx(ref_sol.J, rel=1e-6)
    assert np.abs(sol.u - ref_sol.u).max() < 1e-4
    # the reported J is the J of the returned inputs
    assert sol.J == pytest.approx(ip.cost(x0, xdes, udes, sol.u), rel=1e-12)
    if step != "adaptive":
        assert sol.status is SolveStatus.CONVERGED
    if step == "newton":  # second order: a few tens of iterations at most, and IPOPT's inputs (IPOPT to 1e-12)
        assert sol.iterations <= 40, sol.iterations
        tight = IpoptOCP(
            ocp.model, N=ocp.N, dt=ocp.dt, Q=ocp.cost.Q, R=ocp.cost.R, P=ocp.cost.P, u_min=0.0, u_max=umax, tol=1e-12
        ).solve(x0, xdes, udes)
        assert np.abs(sol.u - tight.u).max() < 1e-6
        assert sol.J <= tight.J * (1 + 1e-12)


def test_bounds_active_in_cases(p1):
    """The cases above really exercise active and inactive bounds."""

    active = []
    for th0, om0, a0, ref, umax in CASES:
        ocp = _ocp(p1, ref * DEG, InputBox(0.0, umax))
        xdes, udes = _refs(ocp.model, ref * DEG, ocp.N)
        sol = solve_ocp(
            ocp,
            np.array([th0 * DEG, om0, a0]),
            xdes,
            udes,
            options=GradientProjection(max_iter=3000, tol=1e-9, step="bb"),
        )
        active.append(bool(np.any((sol.u <= 1e-9) | (sol.u >= umax - 1e-9))))
    assert active == [True, True, False, True]


def test_projection_keeps_inputs_in_bounds(p1, rng):
    ocp = _ocp(p1, bounds=InputBox(0.05, 0.6))
    solver = GPMSolver(ocp, GradientProjection(max_iter=3, step="bb", bb_init=1.0, bb_max=1.0))
    xdes, udes = _refs(ocp.model, 40 * DEG, ocp.N)
    for _ in range(10):
        x0 = np.array([rng.uniform(0.2, 1.5), rng.uniform(-3, 3), rng.uniform(0, 1)])
        sol = solver.solve(x0, xdes, udes, rng.uniform(-5, 5, ocp.N))  # a wild warm start is projected too
        assert np.all(sol.u >= 0.05) and np.all(sol.u <= 0.6)


def test_adaptive_line_search_never_increases_cost(participant, rng):
    ocp = _ocp(participant)
    solver = GPMSolver(ocp, GradientProjection(max_iter=1, step="adaptive"))
    xdes, udes = _refs(ocp.model, 40 * DEG, ocp.N)
    x0 = np.array([participant.params.theta_opt + 0.3, 0.0, 0.0])
    u = rng.uniform(0, 1, ocp.N)
    J_prev = solver.cost_and_gradient(x0, xdes, udes, u)[0]
    decreased = 0
    for _ in range(200):
        sol = solver.solve(x0, xdes, udes, u)
        assert sol.J <= J_prev * (1 + 1e-14) + 1e-15
        assert sol.J == pytest.approx(solver.cost_and_gradient(x0, xdes, udes, sol.u)[0], rel=1e-13)
        decreased += sol.J < J_prev
        J_prev, u = sol.J, sol.u
    assert decreased > 150  # it made progress, not just stayed put


def test_heun_is_second_order(model_p1):
    """The controller's prediction (Heun, input held) converges with order 2 in dt."""
    from fesmpc.control.gpm import GPMSolver

    x0 = np.array([80 * DEG, 0.0, 0.1])
    T = 0.4
    errs, dts = [], [0.02, 0.01, 0.005, 0.0025]
    fine = None
    part = load_participant("P1")
    for dt in dts + [0.0003125]:
        N = int(round(T / dt))
        ocp = OCP(model_p1, QuadraticCost(part.Q, part.R, np.eye(3)), InputBox(), N, dt)
        X = GPMSolver(ocp).predict(x0, np.full(N, 0.4))
        if dt == 0.0003125:
            fine = X[-1]
        else:
            errs.append(X[-1])
    e = [np.linalg.norm(x - fine) for x in errs]
    slope = np.polyfit(np.log(dts), np.log(e), 1)[0]
    assert slope == pytest.approx(2.0, abs=0.15)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(horizon=1), r"`horizon` must be an integer in \[2, 10000\] stages, got 1"),
        (dict(horizon=2.5), r"`horizon` must be an integer"),
        (dict(dt=0.0), r"`dt` must be in \[1e-5, 1\] s, got 0.0"),
        (dict(dt=float("nan")), r"`dt` must be in"),
        (dict(dt=0.1), r"too long for the activation time constant"),
    ],
)
def test_bad_horizon_or_dt(p1, kwargs, match):
    model = KneeModel(p1.params)
    with pytest.raises(OCPDefinitionError, match=match):
        OCP(model, QuadraticCost(p1.Q, p1.R, np.eye(3)), **kwargs)


def test_bad_weights_and_bounds(p1):
    with pytest.raises(OCPDefinitionError, match="`R` must be a finite number > 0"):
        QuadraticCost(p1.Q, 0.0, np.eye(3))
    with pytest.raises(OCPDefinitionError, match="`P` must be positive semidefinite"):
        QuadraticCost(p1.Q, 1.0, -np.eye(3))
    with pytest.raises(OCPDefinitionError, match=r"0 <= lower < upper <= 1, got \[0.5, 0.2\]"):
        InputBox(0.5, 0.2)
    with pytest.raises(OCPDefinitionError, match="`step` must be one of adaptive, bb, newton"):
        GradientProjection(step="lbfgs")
    with pytest.raises(OCPDefinitionError, match="`newton_sigma` must be in"):
        GradientProjection(step="newton", newton_sigma=0.7)
    with pytest.raises(OCPDefinitionError, match="`max_iter` must be an integer >= 1"):
        GradientProjection(max_iter=0)


def test_bad_solver_inputs(p1):
    ocp = _ocp(p1)
    solver = GPMSolver(ocp)
    xdes, udes = _refs(ocp.model, 40 * DEG, ocp.N)
    with pytest.raises(OCPDefinitionError, match=r"`x0` must be finite"):
        solver.solve(np.array([np.nan, 0, 0]), xdes, udes)
    with pytest.raises(OCPDefinitionError, match=r"`xdes` must have shape \(51, 3\), got \(50, 3\)"):
        solver.solve(np.zeros(3), xdes[:-1], udes)
    with pytest.raises(OCPDefinitionError, match=r"references `xdes`, `udes` must be finite"):
        solver.solve(np.zeros(3), xdes, np.full(51, np.inf))


CONVERGENCE_CASES = [
    # (theta0 [deg], reference [deg], upper bound): starts at rest
    (40.0, 20.0, 1.0),  # the adaptive rule used to stall here at a projected gradient norm of 2e-6
    (89.7, 40.0, 1.0),  # from the rest angle; the lower bound is active later in the horizon
    (89.7, 40.0, 0.3),  # the upper (input) bound is active
    (30.0, 60.0, 1.0),  # letting the leg fall: lower bound active
    (60.0, 40.0, 1.0),
]


@pytest.mark.parametrize("case", CONVERGENCE_CASES)
def test_both_step_rules_reach_tol_1e8_and_the_same_cost(p1, case):
    th0, ref, umax = case
    ocp = _ocp(p1, ref * DEG, InputBox(0.0, umax))
    xdes, udes = _refs(ocp.model, ref * DEG, ocp.N)
    x0 = np.array([th0 * DEG, 0.0, 0.0])
    sols = {}
    for step in ("adaptive", "bb"):
        sol = solve_ocp(ocp, x0, xdes, udes, options=GradientProjection(max_iter=5000, tol=1e-8, step=step))
        assert sol.status is SolveStatus.CONVERGED, (step, sol.iterations, sol.grad_norm)
        assert sol.grad_norm <= 1e-8
        # (the adaptive rule's plain gradient steps converge slowly: up to about 1300 iterations here)
        assert sol.iterations <= (2000 if step == "adaptive" else 500), (step, sol.iterations)
        sols[step] = sol
    assert sols["adaptive"].J == pytest.approx(sols["bb"].J, rel=1e-12)
    assert np.abs(sols["adaptive"].u - sols["bb"].u).max() < 1e-7
    if umax < 1.0:
        assert np.any(sols["adaptive"].u >= umax - 1e-12)  # the input bound really is active


def test_offline_adaptive_iterations_equal_real_time_ones_before_the_rule_collapses(p1):
    """The hand-over of a collapsed adaptive line search changes nothing before the collapse: the first
    iterations of an offline solve are those of a real-time solve, bit for bit."""
    ocp = _ocp(p1, 20 * DEG)
    xdes, udes = _refs(ocp.model, 20 * DEG, ocp.N)
    x0 = np.array([40 * DEG, 0.0, 0.0])
    for n in (1, 2, 5, 20, 100):
        rt = GPMSolver(ocp, GradientProjection(max_iter=n)).solve(x0, xdes, udes)
        off = GPMSolver(ocp, GradientProjection(max_iter=n, tol=1e-300)).solve(x0, xdes, udes)
        assert off.status is SolveStatus.MAX_ITER
        assert np.array_equal(off.u, rt.u), n
        # (J itself may differ in the last digit: real time evaluates the last J without the Jacobians, whose
        # generated code rounds differently)
        assert off.J == pytest.approx(rt.J, rel=1e-14)


def test_collapsed_adaptive_line_search_hands_over_and_restarts_its_interval(p1):
    ocp = _ocp(p1, 20 * DEG)
    xdes, udes = _refs(ocp.model, 20 * DEG, ocp.N)
    x0 = np.array([40 * DEG, 0.0, 0.0])
    method = GradientProjection(max_iter=5000, tol=1e-8)
    solver = GPMSolver(ocp, method)
    initial = solver.line_search_state[:4]
    sol = solver.solve(x0, xdes, udes)
    assert sol.status is SolveStatus.CONVERGED
    # the tolerance was out of reach of the adaptive rule alone: near the optimum its trial costs differ from J
    # by rounding only, it shrank its interval to ls_min and then the remaining steps were Barzilai-Borwein ones
    # (and the interval restarted for the next solve, instead of starting it collapsed)
    assert np.array_equal(solver.line_search_state[:4], initial)


@pytest.mark.parametrize("participant", ["P1", "P3"], indirect=True)
def test_newton_steps_never_raise_the_cost(participant, rng):
    """No Gauss-Newton iteration raises J (line search on the true cost; beyond J's rounding), from random
    warm starts with bounds active, and six of them reach the optimum (to 1e-6 of J)."""
    ocp = _ocp(participant, 40 * DEG, InputBox(0.0, 0.6))
    xdes, udes = _refs(ocp.model, 40 * DEG, ocp.N)
    x0 = np.array([70 * DEG, 0.0, 0.05])
    best = GPMSolver(ocp, GradientProjection(max_iter=200, tol=1e-10, step="newton")).solve(x0, xdes, udes)
    for _ in range(3):
        u = rng.uniform(0.0, 0.6, ocp.N)
        Js = []
        s = GPMSolver(ocp, GradientProjection(max_iter=1, step="newton"))
        for _ in range(6):
            sol = s.solve(x0, xdes, udes, u)
            Js.append(sol.J)
            u = sol.u
        # never rises: beyond the rounding of J, where the rule takes the quadratic model's full step
        assert all(b <= a + 1e-14 * abs(a) for a, b in zip(Js, Js[1:])), Js
        assert np.all((u >= 0.0) & (u <= 0.6))
        assert Js[-1] - best.J < 1e-6 * best.J


def test_newton_real_time_stops_once_its_step_is_below_the_input_tolerance(p1):
    """Real-time Newton iterations stop when the Gauss-Newton step would move no input by more than
    ``newton_du_tol``: the step it declines is that small (one more iteration without the test moves no input
    further), the inputs it returns are the optimum's to that order, and from the optimum it takes no step."""
    ocp = _ocp(p1, 40 * DEG, InputBox(0.0, 0.6))
    xdes, udes = _refs(ocp.model, 40 * DEG, ocp.N, varying=True)
    x0 = np.array([70 * DEG, 0.0, 0.05])
    best = GPMSolver(ocp, GradientProjection(max_iter=200, tol=1e-10, step="newton")).solve(x0, xdes, udes)
    u0 = np.clip(best.u + 0.02 * np.sin(np.arange(ocp.N)), 0.0, 0.6)
    tol = 1e-6
    sol = GPMSolver(ocp, GradientProjection(max_iter=10, step="newton", newton_du_tol=tol)).solve(x0, xdes, udes, u0)
    assert 1 < sol.iterations < 10 and sol.status is SolveStatus.STOPPED_EARLY
    once_more = GPMSolver(ocp, GradientProjection(max_iter=1, step="newton", newton_du_tol=0.0))
    nxt = once_more.solve(x0, xdes, udes, sol.u)
    assert np.max(np.abs(nxt.u - sol.u)) <= tol
    assert np.max(np.abs(sol.u - best.u)) < 1e-4 and sol.J - best.J <= 1e-8 * best.J
    at_opt = GPMSolver(ocp, GradientProjection(max_iter=10, step="newton", newton_du_tol=tol)).solve(
        x0, xdes, udes, best.u
    )
    assert at_opt.iterations == 1 and np.array_equal(at_opt.u, best.u)
    with pytest.raises(OCPDefinitionError, match=r"`newton_du_tol` must be a number in \[0, 1\)"):
        GradientProjection(step="newton", newton_du_tol=-1e-6)


def _gauss_newton_model(solver, x0, xdes, udes, u, h=1e-6):
    """The Gauss-Newton model of J at ``u`` built independently of the solver's sweeps: the exact gradient, and
    the Hessian from a central-difference Jacobian of the predicted trajectory (the cost's stage weights)."""
    ocp = solver.ocp
    _, g = solver.cost_and_gradient(x0, xdes, udes, u)
    N, dt = ocp.N, ocp.dt
    G = np.zeros((N + 1, 3, N))
    for j in range(N):
        up, um = u.copy(), u.copy()
        up[j] += h
        um[j] -= h
        G[:, :, j] = (solver.predict(x0, up)[:, :3] - solver.predict(x0, um)[:, :3]) / (2 * h)
    H = 2 * dt * ocp.cost.R * np.eye(N)
    for k in range(1, N + 1):
        W = dt * ocp.cost.Q if k < N else 0.5 * dt * ocp.cost.Q + solver._P
        H += 2 * G[k].T @ W @ G[k]
    return g, H


@pytest.mark.parametrize(
    "name,box,fatigue_weight", [("P1", (0.0, 0.3), None), ("P3", (0.1, 0.25), None), ("P2", (0.0, 0.3), 5.0)]
)
def test_newton_step_is_the_box_constrained_gauss_newton_minimiser(name, box, fatigue_weight, rng):
    """One Newton iteration's step (taken in full) is the minimiser of the Gauss-Newton model within the box,
    as scipy's bounded least squares (BVLS) finds it on the condensed model, from warm starts with many inputs
    at a bound: the active set of the Riccati sweeps is the right one."""
    from scipy.optimize import lsq_linear

    part = load_participant(name)
    ocp = OCP(
        KneeModel(part.params),
        QuadraticCost(part.Q, part.R, np.diag([5.0, 0.1, 0.0])),
        InputBox(*box),
        30,
        0.01,
        fatigue_weight=fatigue_weight,
    )
    xdes, udes = _refs(ocp.model, 40 * DEG, ocp.N, varying=True)
    solver = GPMSolver(ocp, GradientProjection(max_iter=1, step="newton", newton_du_tol=0.0, newton_trials=1))
    full_steps = 0
    for _ in range(6):
        x0 = np.array([rng.uniform(0.4, 1.5), rng.uniform(-2.0, 2.0), rng.uniform(0.0, 0.6)])
        if fatigue_weight is not None:
            x0 = np.append(x0, rng.uniform(0.5, 1.0))
        u = rng.choice([box[0], box[1], 0.5 * (box[0] + box[1])], ocp.N)
        g, H = _gauss_newton_model(solver, x0, xdes, udes, u)
        L = np.linalg.cholesky(H)
        du_qp = lsq_linear(L.T, -np.linalg.solve(L, g), bounds=(box[0] - u, box[1] - u), method="bvls", tol=1e-15).x
        sol = solver.solve(x0, xdes, udes, u)
        if sol.step == 1.0:  # the full step was accepted: u moved by exactly the step
            full_steps += 1
            assert np.max(np.abs((sol.u - u) - du_qp)) < 1e-6
    assert full_steps >= 4


@pytest.mark.parametrize("r_scale", [1e-2, 1e-3])
def test_newton_real_time_never_stops_short_of_the_optimum(r_scale, rng):
    """With a weak input weight the box-constrained step needs its active set right (a clamped input released
    when its multiplier points back into the box) and a fallback where its search fails: a real-time Newton
    solve that says it converged is at the optimum (to 1e-6 of J), from random warm starts at the bounds."""
    part = load_participant("P2")
    for box, wf in [((0.1, 0.25), 5.0), ((0.0, 0.3), None)]:
        model = KneeModel(part.params)
        R = part.R * r_scale
        ocp = OCP(
            model,
            QuadraticCost(part.Q, R, model.terminal_weight(40 * DEG, part.Q, R)),
            InputBox(*box),
            20,
            0.01,
            fatigue_weight=wf,
        )
        xdes, udes = _refs(model, 40 * DEG, ocp.N, varying=True)
        rt = GPMSolver(ocp, GradientProjection(step="newton", max_iter=20))
        off = GPMSolver(ocp, GradientProjection(step="newton", max_iter=2000, tol=1e-9))
        for _ in range(12):
            x0 = np.array([rng.uniform(0.2, 1.55), rng.uniform(-3.0, 3.0), rng.uniform(0.0, 1.0)])
            if wf is not None:
                x0 = np.append(x0, rng.uniform(0.3, 1.0))
            u = rng.choice(box, ocp.N)
            best = off.solve(x0, xdes, udes, u)
            sol = rt.solve(x0, xdes, udes, u)
            assert sol.status in (SolveStatus.STOPPED_EARLY, SolveStatus.FIXED_ITERATIONS)
            if sol.status is SolveStatus.STOPPED_EARLY:
                assert sol.J - best.J <= 1e-6 * abs(best.J), (box, wf, sol.J, best.J)


def test_first_bb_iteration_takes_the_gauss_newton_cauchy_step(p1):
    """The first BB iteration of a solve minimises the Gauss-Newton model along the gradient: its step is
    g'd / d'Hd with d the gradient per unit time and H = 2 G'WG + 2 dt R I, where G d (the trajectory's
    response to d) comes here from finite differences of independent simulations."""
    ocp = _ocp(p1, 40 * DEG)
    xdes, udes = _refs(ocp.model, 40 * DEG, ocp.N)
    x0 = np.array([60 * DEG, 0.0, 0.1])
    s = GPMSolver(ocp, GradientProjection(max_iter=1, step="bb"))
    u = np.full(ocp.N, 0.3)  # no bound active
    J0, g = s.cost_and_gradient(x0, xdes, udes, u)
    dt, N = ocp.dt, ocp.N
    d = g / dt
    h = 1e-6
    Gd = (s.predict(x0, u + h * d) - s.predict(x0, u - h * d)) / (2 * h)  # (N+1, 3)
    Q, P = np.asarray(ocp.cost.Q), np.asarray(ocp.cost.P)
    W = [dt * Q] * (N - 1) + [dt / 2 * Q + P]
    dHd = 2 * sum(Gd[k + 1] @ W[k] @ Gd[k + 1] for k in range(N)) + 2 * dt * ocp.cost.R * (d @ d)
    sol = s.solve(x0, xdes, udes, u)
    assert sol.step == pytest.approx(float(g @ d) / dHd, rel=1e-6)
    assert sol.J < J0


def test_solver_modules_name_every_family_module_they_import():
    """solver_kernels binds each kernel module of the solver to the bound copies of the family modules it
    imports, as its table says: a module importing one not in its row would call the 3-state stages from the
    4-state solver."""
    import ast
    import importlib.util
    from pathlib import Path

    from fesmpc.control.gpm import _SOLVER_MODULES

    bound = {"fesmpc.control._gpm_stages3"}
    for name, imports in _SOLVER_MODULES:
        tree = ast.parse(Path(importlib.util.find_spec(name).origin).read_text())
        imported = {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        family = {m for m in imported if m.startswith("fesmpc.control._gpm_")} - {"fesmpc.control._gpm_layout"}
        assert family == set(imports), name
        assert set(imports) <= bound, f"{name} is bound before a module it imports"
        bound.add(name)
    assert _SOLVER_MODULES[-1][0] == "fesmpc.control._gpm_kernels"
