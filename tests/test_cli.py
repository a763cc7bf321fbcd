"""The command line: ``solve``, ``log show``, ``log convert`` and the exit-code policy (bad input vs a bug)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fesmpc import cli
from fesmpc.control.gpm import GPMSolver, GradientProjection
from fesmpc.control.ocp import OCP, InputBox, QuadraticCost
from fesmpc.model import KneeModel, load_participant
from fesmpc.results import TrialResult
from fesmpc.runtime.log import read_log

DATA = Path(__file__).parent / "data"


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fesmpc.cli", *args], capture_output=True, text=True)


def test_solve_json_is_the_apis_solution():
    r = _cli("solve", "--participant", "P2", "--theta0", "60", "--ref", "30", "--iterations", "25", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    part = load_participant("P2")
    model = KneeModel(part.params)
    ref = math.radians(30.0)
    a_eq, u_eq = model.equilibrium(ref)
    ocp = OCP(
        model,
        QuadraticCost(part.Q, part.R, model.terminal_weight(ref, part.Q, part.R)),
        InputBox(0.0, min(1.0, part.stimulation.u_max)),
        50,
        0.01,
    )
    sol = GPMSolver(ocp, GradientProjection(max_iter=25)).solve(
        np.array([math.radians(60.0), 0.0, 0.0]), np.tile([ref, 0.0, a_eq], (51, 1)), np.full(51, u_eq)
    )
    assert d["J"] == pytest.approx(sol.J, rel=1e-12) and d["iterations"] == sol.iterations == 25
    assert d["J"] < d["J_initial"] and len(d["u"]) == 50 and len(d["theta_deg"]) == 51
    assert np.allclose(d["u"], sol.u, atol=1e-12) and d["theta_deg"][0] == pytest.approx(60.0)
    assert d["status"] == "fixed_iterations"


def test_solve_to_a_tolerance_reports_convergence():
    r = _cli("solve", "--participant", "P1", "--theta0", "40", "--ref", "20", "--tol", "1e-6", "--step", "bb", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["status"] == "converged" and d["grad_norm"] <= 1e-6 and d["iterations"] < 10_000


def test_solve_rejects_an_unreachable_reference():
    r = _cli("solve", "--ref", "150")
    assert r.returncode == 2 and "Traceback" not in r.stderr and "cannot hold 150.000 deg" in r.stderr


@pytest.fixture(scope="module")
def session_log(tmp_path_factory):
    folder = tmp_path_factory.mktemp("log")
    log, out = folder / "s.jsonl", folder / "run"
    r = _cli("run", str(DATA / "short.toml"), "--participant", "P1", "--log", str(log), "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr
    return log, out, json.loads(r.stdout)


def test_log_show_summarises_the_session(session_log):
    log, _, _ = session_log
    r = _cli("log", "show", str(log), "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["samples"] == 400 and d["duration_s"] == pytest.approx(4.0)
    assert d["complete"] is True and d["stop_reason"] == "completed"
    assert d["participant"] == "P1" and d["protocol"] == "short" and d["controller"] == "nmpc"
    assert d["events"] == sum(d["event_kinds"].values())
    text = _cli("log", "show", str(log))
    assert text.returncode == 0 and "samples: 400" in text.stdout


def test_log_convert_gives_the_runs_result(session_log, tmp_path):
    log, run_out, metrics = session_log
    r = _cli("log", "convert", str(log), "--out", str(tmp_path / "conv"))
    assert r.returncode == 0, r.stderr
    conv, direct = TrialResult.load(tmp_path / "conv"), TrialResult.load(run_out)
    assert conv.metrics.ssrms_deg == pytest.approx(metrics["ssrms_deg"], rel=1e-9)
    assert conv.metrics.transient_rms_deg == pytest.approx(metrics["transient_rms_deg"], rel=1e-9)
    assert np.allclose(conv.series.u, direct.series.u, rtol=0, atol=1e-9)
    assert len(read_log(log).series) == len(conv.series) == 400
    # the delivered and the requested current both reach the converted folder (the simulated leg gets what
    # was requested: no device in between)
    header = (tmp_path / "conv" / "timeseries.csv").read_text().splitlines()[0].split(",")
    assert "current_mA" in header and "current_req_mA" in header
    assert np.allclose(conv.series.current_mA, direct.series.current_req_mA, rtol=0, atol=1e-6)
    assert conv.series.current_mA.max() > 0
    # refuses to overwrite
    again = _cli("log", "convert", str(log), "--out", str(tmp_path / "conv"))
    assert again.returncode == 2 and "exists and is not empty" in again.stderr


def test_log_show_of_a_missing_file_is_bad_input(tmp_path):
    r = _cli("log", "show", str(tmp_path / "nope.jsonl"))
    assert r.returncode == 2 and "does not exist" in r.stderr and "Traceback" not in r.stderr


def test_an_internal_error_is_a_crash_not_bad_input(monkeypatch, capsys):
    """Only the project's own error types become "bad input, exit 2"; a ValueError from a bug propagates."""
    import fesmpc.experiments.run  # noqa: F401 - the module (the package's attribute `run` is the function)

    run_module = sys.modules["fesmpc.experiments.run"]

    def broken(cfg, **kwargs):
        raise ValueError("operands could not be broadcast together")  # what a bug looks like

    monkeypatch.setattr(run_module, "run", broken)
    with pytest.raises(ValueError, match="broadcast"):
        cli.main(["run", "regulation"])
    assert "bad input" not in capsys.readouterr().err


def test_bad_settings_are_bad_input(capsys):
    assert cli.main(["run", "regulation", "--iterations", "0"]) == 2
    assert "`iterations` must be an integer in [1, 1000], got 0" in capsys.readouterr().err


# ------------------------------------------------------------------------------------ the person last
RIG_FILE = (
    '[stimulator]\ndevice = "rehastim2"\nport = "/dev/fesmpc-never-opened"\nchannel = 1\npulse_width_us = 300\n'
    'frequency_hz = 33\n[angle]\ndevice = "serial-encoder"\nport = "/dev/fesmpc-never-opened-too"\n'
    'counts_per_rev = 4000\n[torque]\ndevice = "serial-encoder"\nNm_per_count = 0.01\n'
)


class _Terminal:
    """A terminal at which an experimenter would type ``answer``; remembers every prompt it was shown."""

    def __init__(self, monkeypatch, answer: str) -> None:
        self.prompts: list[str] = []
        self.answer = answer
        monkeypatch.setattr(sys.stdin, "isatty", lambda: True)
        monkeypatch.setattr("builtins.input", self.ask)

    def ask(self, prompt: str = "") -> str:
        self.prompts.append(prompt)
        return self.answer


@pytest.mark.parametrize(
    "args, message",
    [
        (["run", "id-pendulum", "--monitor", "0"], "live monitor does not show identification tests"),
        (["run", "id-pendulum", "--log", "x.jsonl"], "crash-safe session log"),
        (["collect-id", "--rest-s", "-5", "--out", "battery"], "`rest_s` must be in [0, 3600] s"),
        (["collect-id", "--out", "busy"], "exists and is not empty"),
    ],
)
def test_the_experimenter_is_asked_only_after_every_check(tmp_path, monkeypatch, capsys, args, message):
    """Identification tests on a rig have the experimenter confirm the largest current: that comes after
    every option, file and folder is checked, so nobody confirms a current for a run that is then refused."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "rig.toml").write_text(RIG_FILE)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "keep").write_text("x")
    terminal = _Terminal(monkeypatch, answer="0")
    assert cli.main([*args, "--participant", "P1", "--rig", "rig.toml"]) == 2
    assert message in capsys.readouterr().err
    assert terminal.prompts == []  # refused before anyone was asked


def test_with_every_check_passed_the_experimenter_confirms_before_anything_opens(tmp_path, monkeypatch, capsys):
    """The control of the test above: the same command with good options asks for the current, and a wrong
    answer stops it before the rig (whose ports do not exist) is opened."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "rig.toml").write_text(RIG_FILE)
    terminal = _Terminal(monkeypatch, answer="0")
    assert cli.main(["collect-id", "--participant", "P1", "--rig", "rig.toml", "--out", "battery"]) == 2
    err = capsys.readouterr().err
    assert "not confirmed (typed '0'); nothing was stimulated" in err and "device error" not in err
    assert len(terminal.prompts) == 1 and "Type 70 to confirm" in terminal.prompts[0]  # P1's limit
    assert not (tmp_path / "battery").exists()


def test_every_option_of_a_trial_is_on_the_command_line_with_its_one_help_text():
    """``fesmpc run`` offers each field of RunConfig and SessionJob, with the help text declared there."""
    import argparse
    import dataclasses

    from fesmpc.experiments.config import RunConfig
    from fesmpc.options import options_of
    from fesmpc.workflows.session import SessionJob

    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    run_parser = sub.choices["run"]
    by_dest = {a.dest: a for a in run_parser._actions}
    for config in (RunConfig, SessionJob):
        for f, opt in options_of(config):
            assert f.name in by_dest, f.name
            assert by_dest[f.name].help.startswith(opt.help), f.name
    # and no field of a trial escapes the declarations (the parsed rig is derived from `rig`)
    assert {f.name for f in dataclasses.fields(RunConfig) if f.init} - {"parsed_rig"} == {
        f.name for f, _ in options_of(RunConfig)
    }


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("step", "steepest", r"`step` must be one of adaptive, bb, newton, got 'steepest'"),
        ("terminal", "moving", r"`terminal` must be one of fixed, per_reference, got 'moving'"),
        ("velocity_filter_s", 0.0, r"`velocity_filter_s` must be None or a time constant in \(0, 1\] s"),
        ("velocity_filter_s", float("nan"), r"`velocity_filter_s` must be None"),
    ],
)
def test_the_options_that_were_not_checked_are(field, value, message):
    from fesmpc.errors import InputError
    from fesmpc.experiments.config import RunConfig
    from fesmpc.experiments.run import run_protocol

    with pytest.raises(InputError, match=message):
        RunConfig(**{field: value})
    with pytest.raises(InputError, match=message):  # run_protocol passes its keywords through
        run_protocol("regulation", "P1", **{field: value})
    with pytest.raises(TypeError, match="unexpected keyword"):
        run_protocol("regulation", "P1", iteration=3)
