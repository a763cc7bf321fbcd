"""Offset-free and fatigue-aware NMPC: the 4-state problem's exact gradient, the observers' Jacobians and
detectability conditions, closed-loop tracking under static mismatch, fitness tracking, the fatigue trade-off,
and the estimates recorded by the session (in process and over the UDP rig)."""

import dataclasses
import math
import time
import tomllib
from importlib import resources

import numpy as np
import pytest

from fesmpc import cli
from fesmpc.control.gpm import GPMSolver, GradientProjection
from fesmpc.control.nmpc import NMPC
from fesmpc.control.ocp import OCP, InputBox, OCPDefinitionError, QuadraticCost
from fesmpc.errors import InputError
from fesmpc.estimation import DisturbanceEKF, UnobservableDisturbanceError, check_offset_free
from fesmpc.experiments.run import RunConfig, run, run_protocol
from fesmpc.model import KneeModel, load_participant
from fesmpc.model.participants import participant_from_dict
from fesmpc.results import TimeSeries
from fesmpc.runtime.log import read_log

DEG = math.pi / 180


def _references(model, angle_deg, N=50):
    a, _ = model.equilibrium(angle_deg * DEG)
    return np.tile([angle_deg * DEG, 0.0, a], (N + 1, 1)), np.full(N + 1, a)


# ------------------------------------------------------------------------------------ the 4-state problem
@pytest.mark.parametrize("wf", [0.0, 80.0])
def test_fitness_problem_gradient_equals_finite_differences(p1, model_p1, wf):
    P = model_p1.terminal_weight(40 * DEG, p1.Q, p1.R)
    ocp = OCP(model_p1, QuadraticCost(p1.Q, p1.R, P), InputBox(0.0, 1.0), 50, 0.01, fatigue_weight=wf)
    assert ocp.nx == 4
    solver = GPMSolver(ocp)
    xdes, udes = _references(model_p1, 40)
    x0 = np.array([30 * DEG, 0.2, 0.3, 0.98])
    u = np.random.default_rng(1).uniform(0.3, 0.9, 50)
    J, g = solver.cost_and_gradient(x0, xdes, udes, u)
    h = 1e-6
    fd = np.array(
        [
            (
                solver.cost_and_gradient(x0, xdes, udes, u + h * e)[0]
                - solver.cost_and_gradient(x0, xdes, udes, u - h * e)[0]
            )
            / (2 * h)
            for e in np.eye(50)
        ]
    )
    assert np.max(np.abs(g - fd)) <= 1e-6 * max(1.0, np.max(np.abs(g)))
    # the cost is the tracking cost plus wf times the predicted loss of fitness: check it on the prediction
    X = solver.predict(x0, u)
    assert X[-1, 3] < x0[3]  # stimulated, the muscle tires over the horizon
    J0, _ = GPMSolver(dataclasses.replace(ocp, fatigue_weight=0.0)).cost_and_gradient(x0, xdes, udes, u)
    assert J == pytest.approx(J0 + wf * (x0[3] - X[-1, 3]), rel=1e-12)


def test_fitness_weight_lowers_the_optimal_stimulation(p1, model_p1):
    P = model_p1.terminal_weight(40 * DEG, p1.Q, p1.R)
    xdes, udes = _references(model_p1, 40)
    x0 = np.array([40 * DEG, 0.0, udes[0], 0.9])
    sols = []
    for wf in (0.0, 500.0):
        ocp = OCP(model_p1, QuadraticCost(p1.Q, p1.R, P), InputBox(0.0, 1.0), 50, 0.01, fatigue_weight=wf)
        sol = GPMSolver(ocp, GradientProjection(max_iter=5000, tol=1e-9)).solve(x0, xdes, udes)
        assert sol.status.name == "CONVERGED"
        sols.append(sol)
    assert sols[1].u.sum() < sols[0].u.sum() - 0.05  # it trades tracking for fitness
    assert sols[1].x[-1, 3] > sols[0].x[-1, 3]


def test_bad_fatigue_weights_are_errors(p1, model_p1):
    cost = QuadraticCost(p1.Q, p1.R, model_p1.terminal_weight(40 * DEG, p1.Q, p1.R))
    with pytest.raises(OCPDefinitionError, match="fatigue_weight"):
        OCP(model_p1, cost, fatigue_weight=-1.0)
    with pytest.raises(OCPDefinitionError, match="needs the fatigue observer"):
        NMPC.for_participant(p1, model=model_p1, fatigue_weight=10.0)
    with pytest.raises(InputError, match="needs the fatigue observer"):
        RunConfig(fatigue_weight=5.0)
    with pytest.raises(InputError, match="feeds the NMPC"):
        RunConfig(controller="pid", observer="offset")
    with pytest.raises(InputError, match="observer"):
        RunConfig(observer="kalman")


# ------------------------------------------------------------------------------------ the observers
def _heun(model, kind, z, u, disturbance="torque"):
    """One Heun step of the augmented model, written independently of the kernels (with the model's rhs)."""
    p_mu = model.mu
    n = 3 if kind == "offset" else 4
    d = z[n]
    tau = d if disturbance == "torque" else 0.0
    mu = p_mu * (1 + d) if disturbance == "gain" else p_mu
    m = KneeModel(model.params, mu=mu, tau_d=tau)
    f = (lambda x: m.rhs(x, u)) if kind == "offset" else (lambda x: m.rhs_fatigue(x, u))
    x = z[:n]
    r1 = f(x)
    r2 = f(x + 0.01 * r1)
    return np.append(x + 0.005 * (r1 + r2), d)


@pytest.mark.parametrize("kind,disturbance", [("offset", "torque"), ("offset", "gain"), ("fatigue", "torque")])
def test_observer_prediction_and_its_jacobian_are_the_heun_step(model_p1, kind, disturbance):
    ekf = DisturbanceEKF(model_p1, 0.01, kind, disturbance=disturbance, measured_torque=False)
    z = np.array(
        [35 * DEG, 0.3, 0.25] + ([0.85] if kind == "fatigue" else []) + [0.7 if disturbance == "torque" else -0.05]
    )
    u = 0.3
    nz = len(z)
    zero = np.zeros((nz, nz))
    # the covariance of a rank-one P = e_j e_j' becomes phi_j phi_j' with Qn = 0: read each column of Phi
    ekf._Qn[:] = zero
    phi = np.empty((nz, nz))
    for j in range(nz):
        ekf.z[:] = z
        ekf.P[:] = zero
        ekf.P[j, j] = 1.0
        ekf._predict(u)
        phi[:, j] = ekf.P[:, j] / math.sqrt(ekf.P[j, j])
    assert np.allclose(ekf.z, _heun(model_p1, kind, z, u, disturbance), rtol=0, atol=1e-12)
    h = 1e-6
    fd = np.column_stack(
        [
            (_heun(model_p1, kind, z + h * e, u, disturbance) - _heun(model_p1, kind, z - h * e, u, disturbance))
            / (2 * h)
            for e in np.eye(nz)
        ]
    )
    assert np.allclose(phi, fd, rtol=1e-6, atol=1e-8)


def test_offset_free_conditions(p1, model_p1):
    angles = [20 * DEG, 40 * DEG, 60 * DEG]
    check_offset_free(model_p1, angles)  # a torque offset: observable at every angle
    check_offset_free(model_p1, angles, disturbances=("gain",))  # a gain: where the muscle is stimulated
    check_offset_free(model_p1, angles, kind="fatigue")
    with pytest.raises(UnobservableDisturbanceError, match='not stimulated at that angle.*use disturbance "torque"'):
        check_offset_free(model_p1, [model_p1.rest_angle], disturbances=("gain",))
    with pytest.raises(UnobservableDisturbanceError, match="2 disturbances .* one measured output"):
        check_offset_free(model_p1, angles, disturbances=("torque", "gain"))
    with pytest.raises(InputError, match="unknown disturbance 'friction'"):
        check_offset_free(model_p1, angles, disturbances=("friction",))
    # the controller checks its reference when it gets it
    from fesmpc.control.reference import ReferenceSchedule, ReferenceTrajectory

    ekf = DisturbanceEKF(model_p1, 0.01, "offset", disturbance="gain")
    ctrl = NMPC.for_participant(p1, model=model_p1, observer=ekf)
    rest = ReferenceTrajectory(model_p1, ReferenceSchedule(((0.0, model_p1.rest_angle),)), 0.01, 10, 50)
    with pytest.raises(UnobservableDisturbanceError):
        ctrl.set_reference(rest)


def test_fatigue_observer_needs_the_participants_fatigue_table(p1):
    data = tomllib.loads(resources.files("fesmpc.model.data").joinpath("P1.toml").read_text())
    del data["fatigue"]
    part = participant_from_dict(data, "no-fatigue.toml")
    assert not part.has_fatigue_table and p1.has_fatigue_table
    with pytest.raises(InputError, match=r"no \[fatigue\] table.*add \[fatigue\] with mu_min, T_fat_s and T_rec_s"):
        DisturbanceEKF.for_participant(part, KneeModel(part.params), 0.01, "fatigue")
    DisturbanceEKF.for_participant(part, KneeModel(part.params), 0.01, "offset")  # the offset observer is fine


# ------------------------------------------------------------------------------------ closed loop
@pytest.mark.parametrize("name,seed", [("P1", 3), ("P2", 9), ("P3", 3)])
def test_offset_free_removes_the_offset_of_a_10_percent_static_mismatch(name, seed):
    part = load_participant(name)
    part = dataclasses.replace(part, virtual=dataclasses.replace(part.virtual, static_spread=0.10))
    chapter = run_protocol("steps", part, plant="virtual", seed=seed)
    free = run_protocol("steps", part, plant="virtual", seed=seed, observer="offset")
    assert max(chapter.metrics.ssrms_deg) > 2.0  # the chapter's NMPC has an offset on this leg ...
    assert max(free.metrics.ssrms_deg) < 0.5  # ... the offset-free one has none
    # the first transient (from rest, where both start alike) is no worse than the chapter's by more than 10 %
    assert free.metrics.transient_rms_deg[0] <= 1.1 * chapter.metrics.transient_rms_deg[0]
    s = free.series
    on = s.t >= 10.0
    assert np.all(np.isfinite(s.d_est[on])) and np.all(np.isnan(s.mu_est))
    assert np.all(np.isnan(chapter.series.d_est))


def test_offset_free_changes_nothing_on_the_exact_plant(shared_run):
    a = shared_run("regulation", "P2", plant="exact")
    b = run_protocol("regulation", "P2", plant="exact", observer="offset")
    assert max(b.metrics.ssrms_deg) < 0.1
    assert abs(b.metrics.transient_rms_deg[0] - a.metrics.transient_rms_deg[0]) < 0.02 * a.metrics.transient_rms_deg[0]
    assert np.max(np.abs(b.series.d_est[b.series.t > 10.0])) < 0.5  # no offset to find [N m]


def test_fitness_estimate_follows_the_leg_and_the_weight_trades_tracking_for_fatigue():
    res = {
        w: run_protocol("fatigue", "P1", plant="virtual", observer="fatigue", fatigue_weight=w) for w in (0.0, 300.0)
    }
    s = res[0.0].series
    after = s.t >= 15.0  # regulation starts at 5 s: after its first 10 s
    assert np.sqrt(np.mean((s.mu_est[after] - s.mu_true[after]) ** 2)) < 0.05
    assert s.mu_true[-1] < 0.8  # the leg really tired
    assert max(res[0.0].metrics.ssrms_deg) < 0.5
    # a higher weight: less stimulation, more of the muscle left after the session, a larger tracking error
    hi = res[300.0].metrics
    assert hi.ntt_s > res[0.0].metrics.ntt_s and hi.rms_current_mA < res[0.0].metrics.rms_current_mA
    assert max(hi.ssrms_deg) > max(res[0.0].metrics.ssrms_deg)
    assert res[300.0].metadata["controller_settings"]["fatigue_weight"] == 300.0


def test_cli_run_records_the_observer_state(tmp_path, capsys):
    out = tmp_path / "run"
    log = tmp_path / "session.jsonl"
    assert (
        cli.main(
            [
                "run",
                "regulation",
                "--participant",
                "P3",
                "--plant",
                "virtual",
                "--observer",
                "offset",
                "--out",
                str(out),
                "--log",
                str(log),
            ]
        )
        == 0
    )
    series = TimeSeries.read_csv(out / "timeseries.csv")
    logged = read_log(log).series
    late = series.t > 15.0
    assert np.all(np.isfinite(series.d_est[late])) and np.allclose(
        series.d_est, logged.d_est, equal_nan=True, rtol=1e-9, atol=1e-9
    )
    assert max(np.abs(np.degrees(series.theta[late] - series.theta_ref[late]))) < 0.5
    assert cli.main(["run", "regulation", "--controller", "pid", "--observer", "offset"]) == 2
    assert "feeds the NMPC" in capsys.readouterr().err


@pytest.mark.realtime
def test_an_observer_slow_to_load_costs_no_sample_of_a_udp_session(tmp_path, monkeypatch):
    # the observer's compiled code takes long to load (a first run on an empty numba cache, a loaded machine):
    # it must be loaded before the rig is connected, which streams from the connection on
    from fesmpc.estimation import DisturbanceEKF
    from test_udp import rig_sim

    loaded, first = DisturbanceEKF.warmup, []

    def slow_warmup(self):  # slow the first time only, as a load from the cache is
        if not first:
            first.append(time.sleep(0.5))
        loaded(self)

    monkeypatch.setattr(DisturbanceEKF, "warmup", slow_warmup)
    proto = tmp_path / "short.toml"
    proto.write_text('name = "short"\nduration_s = 1.0\nreference = [[0.2, 30.0]]\n[windows]\nsteady = [[0.5, 1.0]]\n')
    with rig_sim("--participant", "P1") as sim:
        res = run(RunConfig(protocol=str(proto), participant="P1", rig=sim.url, observer="offset"))
        sim.terminate()
    assert res.metadata["stop_reason"] == "completed"
    # every sample from the first (a load after the connection lost the session's start: 150 samples); a
    # loaded machine may lose an isolated sample later (a datagram overtaken by the next), two at most
    k = np.round(res.series.t / 0.01).astype(int)
    assert k[:5].tolist() == [0, 1, 2, 3, 4] and 98 <= len(set(k.tolist())) <= 100 and k[-1] == 99, k
    assert not [e for e in res.events if e["kind"] == "rig_rig_watchdog"], [e["kind"] for e in res.events]


@pytest.mark.realtime
def test_offset_free_nmpc_over_the_udp_rig(tmp_path):
    from test_udp import rig_sim

    proto = tmp_path / "short.toml"
    proto.write_text(
        'name = "short"\nduration_s = 4.0\nreference = [[0.5, 40.0]]\n'
        "[windows]\ntransient = [[0.5, 2.5]]\nsteady = [[2.5, 4.0]]\n"
    )
    with rig_sim("--participant", "P1", "--plant", "virtual") as sim:
        res = run(
            RunConfig(
                protocol=str(proto), participant="P1", rig=sim.url, observer="offset", log=str(tmp_path / "rig.jsonl")
            )
        )
        sim.terminate()
    assert res.metadata["stop_reason"] == "completed"
    s = res.series
    assert np.all(np.isfinite(s.d_est[s.t > 1.0]))
    assert np.allclose(read_log(tmp_path / "rig.jsonl").series.d_est, s.d_est, equal_nan=True)
    assert abs(np.degrees(s.theta[-1]) - 40.0) < 1.0


# ------------------------------------------------------------------------------------ the report's comparison
def _point(part, label, w, ss, ntt):
    return {
        "participant_name": part,
        "label": label,
        "fatigue_weight": w,
        "ssrms_deg": [ss],
        "ntt_s": ntt,
        "rms_current_mA": 50.0,
    }


def test_trade_off_positions_are_computed_from_the_curve():
    from fesmpc.analysis.comparison import comparison_summary

    curve = [
        _point("P1", "fatigue-aware NMPC", w, ss, ntt)
        for w, ss, ntt in ((0.0, 0.05, 21.0), (100.0, 2.0, 22.0), (1000.0, 8.0, 24.0))
    ]
    pts = [
        _point("P1", "chapter NMPC", None, 6.0, 22.5),  # the curve has 2 * 4^0.25 = 2.83 deg at 22.5 s: above
        _point("P1", "PID", None, 0.04, 21.01),  # at the curve's low end (within 0.2 %), with less error
        _point("P1", "other", None, 1.0, 30.0),
    ]  # beyond the curve
    pos = comparison_summary([], curve + pts)["positions"]
    assert pos["P1 chapter NMPC"]["where"] == "above"
    assert pos["P1 chapter NMPC"]["curve_ssrms_deg"] == pytest.approx(2.0 * 4.0**0.25, rel=1e-9)
    assert pos["P1 PID"]["where"] == "below" and pos["P1 PID"]["curve_ssrms_deg"] == 0.05
    assert pos["P1 other"]["where"] == "outside"


def test_reproduce_with_observers_adds_the_comparison_section(tmp_path):
    from fesmpc.workflows.compare import ComparisonConfig
    from fesmpc.workflows.reproduce import ReproduceConfig, reproduce

    cmp = ComparisonConfig(
        participants=("P2",), protocols=("regulation",), seeds=(0,), jobs=1, example_participant="P2"
    )
    paths = reproduce(
        tmp_path / "out",
        ReproduceConfig(participants=("P2",), protocols=("regulation",), plants=("exact",), observers=cmp),
        progress=False,
    )
    md = paths["report_md"].read_text()
    chapter, beyond = md.split("## Beyond the chapter: offset-free and fatigue-aware NMPC")
    assert "Table 4.1" in chapter
    assert "| regulation P2 |" in beyond and "offset-free NMPC" in beyond
    rows = __import__("json").loads((tmp_path / "out" / "observers" / "trials.json").read_text())["rows"]
    by = {r["label"]: r for r in rows}
    assert set(by) == {"chapter NMPC", "offset-free NMPC", "fatigue-aware NMPC", "PID"}
    assert max(by["offset-free NMPC"]["ssrms_deg"]) < 0.5 < max(by["chapter NMPC"]["ssrms_deg"])
    assert "(below the 0.5 deg target)" in beyond
    for name in ("observers_ssrms.png", "observers_regulation.png"):
        assert (tmp_path / "out" / "figures" / name).stat().st_size > 1000
