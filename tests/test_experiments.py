"""The chapter's protocols end to end: properties of the metrics that could fail, and the metrics themselves
against the numbers recorded from the full reproduce (tests/data/report_regression.json)."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fesmpc.experiments.run import RunConfig, run, run_protocol
from fesmpc.results import OutputFolderError, TrialResult

PARTICIPANTS = ("P1", "P2", "P3")


def _regression():
    path = Path(__file__).with_name("data") / "make_report_regression.py"
    spec = importlib.util.spec_from_file_location("make_report_regression", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


REGRESSION = _regression()
RECORDED = REGRESSION.load()["numbers"]
# The trials below are the recorded reproduce's (5 NMPC iterations, seed 0: run_protocol's defaults).
assert REGRESSION.CONFIG["iterations"] == 5 and REGRESSION.CONFIG["seed"] == 0


def recorded(value, want):
    """``value`` is the recorded number(s) ``want``: relative REL_TOL = 2e-4, below the finest change the
    report's 3 significant figures show (5e-4) and above the noise another platform's last bits make through a
    closed loop (4e-5 seen); any change of an experiment moves a number by more (see
    tests/data/make_report_regression.py)."""
    return value == pytest.approx(want, rel=REGRESSION.REL_TOL, abs=REGRESSION.ABS_TOL)


@pytest.mark.parametrize("name", PARTICIPANTS)
@pytest.mark.parametrize("protocol", ["regulation", "steps"])
def test_exact_plant_ssrms_below_0_1_deg(shared_run, name, protocol):
    r = shared_run(protocol, name, plant="exact")
    assert len(r.metrics.ssrms_deg) == (1 if protocol == "regulation" else 3)
    assert max(r.metrics.ssrms_deg) < 0.1, r.metrics.ssrms_deg  # the exact model settles on its equilibrium
    want = RECORDED[protocol][name]["exact"]
    assert recorded(r.metrics.ssrms_deg, want["ssrms_deg"])
    assert recorded(r.metrics.transient_rms_deg, want["transient_rms_deg"])
    s = r.series
    assert np.all(s.u[s.t < 5.0] == 0.0)  # stimulation off before regulation
    assert np.all((s.u >= 0.0) & (s.u <= 1.0))


@pytest.mark.parametrize("name", PARTICIPANTS)
def test_virtual_participant_regulation_is_the_recorded_one_and_worse_than_exact(shared_run, name):
    r = shared_run("regulation", name, plant="virtual", seed=0)
    want = RECORDED["regulation"][name]["virtual"]
    assert recorded(r.metrics.ssrms_deg, want["ssrms_deg"])
    assert recorded(r.metrics.transient_rms_deg, want["transient_rms_deg"])
    exact = shared_run("regulation", name, plant="exact")
    assert r.metrics.ssrms_deg[0] > 3 * exact.metrics.ssrms_deg[0]  # mismatch costs accuracy


def test_virtual_participant_reproducible_and_seed_dependent():
    a = run_protocol("regulation", "P2", plant="virtual", seed=7)
    b = run_protocol("regulation", "P2", plant="virtual", seed=7)
    c = run_protocol("regulation", "P2", plant="virtual", seed=8)
    assert np.array_equal(a.series.theta, b.series.theta) and np.array_equal(a.series.u, b.series.u)
    assert not np.allclose(a.series.theta, c.series.theta)


def test_disturbance_shows_two_impulses(shared_run):
    r = shared_run("disturbance", "P1", plant="exact")
    s = r.series
    err = np.abs(np.rad2deg(s.theta - s.theta_ref))
    quiet = err[(s.t >= 12) & (s.t < 14.9)].max()
    first = err[(s.t >= 15) & (s.t < 17)].max()
    second = err[(s.t >= 25) & (s.t < 27)].max()
    assert first > 0.5 and second > 0.5 and quiet < 0.05
    # the load cell saw the taps, about 10 N m
    assert s.torque.max() == pytest.approx(10.0, rel=0.1)
    assert np.all(s.torque[(s.t > 15.1) & (s.t < 24.9)] == 0.0)
    # and the controller rejected them
    assert err[(s.t >= 22) & (s.t < 24.9)].max() < 0.1
    want = RECORDED["disturbance"]["P1"]["exact"]
    assert recorded(r.metrics.ssrms_deg, want["ssrms_deg"])
    assert recorded(r.metrics.transient_rms_deg, want["transient_rms_deg"])


@pytest.mark.parametrize("name", PARTICIPANTS)
def test_fatigue_findings(shared_run, name):
    nmpc = shared_run("fatigue", name, plant="exact", controller="nmpc")
    pid = shared_run("fatigue", name, plant="exact", controller="pid")
    n, p = nmpc.metrics, pid.metrics
    assert p.ssrms_deg[0] < n.ssrms_deg[0]  # PID keeps the angle better...
    assert p.rms_current_mA > n.rms_current_mA  # ...by raising the current...
    assert n.ntt_s > p.ntt_s  # ...and leaves the muscle more fatigued
    assert n.peak_torque_Nm == pytest.approx(p.peak_torque_Nm)  # fresh muscle on both "days"
    # the NMPC's error grows as fatigue sets in (after about 30 s)
    s = nmpc.series
    e = np.rad2deg(s.theta - s.theta_ref)
    early = np.sqrt(np.mean(e[(s.t >= 10) & (s.t < 30)] ** 2))
    late = np.sqrt(np.mean(e[(s.t >= 30) & (s.t < 60)] ** 2))
    assert late > 1.5 * early
    assert s.mu_true[-1] < 0.9 and pid.series.mu_true[-1] < s.mu_true[-1]
    assert len(nmpc.isometric_pre) == 200 and len(nmpc.isometric_post) == 3000
    for result, m in ((nmpc, n), (pid, p)):
        want = RECORDED["fatigue"][name]["exact"][result.metadata["controller"]]
        for metric in ("peak_torque_Nm", "ssrms_deg", "rms_current_mA", "ntt_s"):
            assert recorded(getattr(m, metric), want[metric]), (result.metadata["controller"], metric)


def test_result_folder_round_trip_and_no_silent_overwrite(tmp_path):
    r = run(RunConfig(protocol="regulation", participant="P3", controller="lqr"))
    out = r.save(tmp_path / "run")
    back = TrialResult.load(out)
    assert np.allclose(back.series.theta, r.series.theta, rtol=1e-9)
    assert back.metrics.ssrms_deg == pytest.approx(r.metrics.ssrms_deg, rel=1e-12)
    assert back.metadata["participant"] == "P3" and back.metadata["controller"] == "lqr"
    header = (out / "timeseries.csv").read_text().splitlines()[0]
    assert "theta_meas_deg" in header and "current_mA" in header and "t_s" in header
    with pytest.raises(OutputFolderError, match="exists and is not empty"):
        r.save(out)


def test_cli_run_json(tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "fesmpc.cli",
            "run",
            "steps",
            "--participant",
            "P1",
            "--plant",
            "exact",
            "--controller",
            "nmpc",
            "--iterations",
            "2",
            "--json",
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert len(d["transient_rms_deg"]) == 3 and len(d["ssrms_deg"]) == 3
    assert set(d["step_time_us"]) == {"mean", "median", "p99", "max"}
    assert "ntt_s" not in d and d["rms_current_mA"] > 15
    # the printed metrics are the API's for the same trial (JSON keeps every digit)
    m = run_protocol("steps", "P1", plant="exact", controller="nmpc", iterations=2).metrics
    assert d["ssrms_deg"] == m.ssrms_deg and d["transient_rms_deg"] == m.transient_rms_deg
    assert d["rms_current_mA"] == m.rms_current_mA


def test_cli_run_refuses_non_empty_out(tmp_path):
    (tmp_path / "x").write_text("keep me")
    r = subprocess.run(
        [sys.executable, "-m", "fesmpc.cli", "run", "regulation", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "exists and is not empty" in r.stderr and "Traceback" not in r.stderr
    assert (tmp_path / "x").read_text() == "keep me"


def test_cli_run_bad_protocol_file(tmp_path):
    bad = tmp_path / "p.toml"
    bad.write_text('name = "x"\nduration_s = 10.0\nreference = [[1.0, 100.0]]\n')
    r = subprocess.run([sys.executable, "-m", "fesmpc.cli", "run", str(bad)], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "field `reference[0]`" in r.stderr and "cannot hold 100.000 deg" in r.stderr


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("iterations", 0, r"`iterations` must be an integer in \[1, 1000\], got 0"),
        ("iterations", True, r"`iterations` must be an integer"),
        ("seed", -1, r"`seed` must be a non-negative integer, got -1"),
        ("plant", "rigid", r"`plant` must be one of exact, virtual, got 'rigid'"),
        ("controller", "mpc", r"`controller` must be one of .*got 'mpc'"),
        ("fallback", "lqr", r"`fallback` must be 'none' or 'pid', got 'lqr'"),
        ("rig_spin_ms", 5.0, r"`rig_spin_ms` must be in \[0, 5\) ms .*got 5.0"),
        ("rig_spin_ms", float("nan"), r"`rig_spin_ms` must be in \[0, 5\) ms"),
    ],
)
def test_run_config_names_the_bad_field(field, value, message):
    with pytest.raises(ValueError, match=message):
        RunConfig(**{field: value})
