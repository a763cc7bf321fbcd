"""``--plant-participant``: the simulated leg follows one participant while the controller uses another."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

import fesmpc
from fesmpc.errors import InputError
from fesmpc.experiments.run import RunConfig
from fesmpc.model import KneeModel, load_participant


def test_the_same_participant_as_plant_changes_nothing(shared_run):
    a = shared_run("regulation", "P1")
    b = fesmpc.run_protocol("regulation", "P1", plant_participant="P1")
    assert a.metrics.ssrms_deg == b.metrics.ssrms_deg and np.array_equal(a.series.u, b.series.u)


def test_the_leg_is_the_other_participant(shared_run):
    res = shared_run("regulation", "P1", plant_participant="P2")
    assert res.metadata["participant"] == "P1" and res.metadata["plant_participant"] == "P2"
    before = res.series.t < 5.0  # no stimulation before the reference starts: the leg hangs at its own rest
    rest = {p: math.degrees(KneeModel(load_participant(p).params).rest_angle) for p in ("P1", "P2")}
    assert abs(rest["P1"] - rest["P2"]) > 0.05
    assert np.degrees(res.series.theta_true[before][-1]) == pytest.approx(rest["P2"], abs=0.01)
    # the NMPC built on P1 has no integral action: on P2's leg it holds 40 deg with an offset it would not have
    # on its own leg
    own = shared_run("regulation", "P1")
    assert res.metrics.ssrms_deg[0] > 10 * own.metrics.ssrms_deg[0]


def test_the_current_reaches_the_leg_through_its_own_threshold(tmp_path, shared_run):
    text = fesmpc.__path__[0] + "/model/data/P1.toml"
    raised = (
        open(text)
        .read()
        .replace("I_thr_mA = 15.0", "I_thr_mA = 25.0")
        .replace('name = "P1"', 'name = "P1_high_threshold"')
    )
    path = tmp_path / "P1_high.toml"
    path.write_text(raised)
    s_ctrl, s_leg = load_participant("P1").stimulation, load_participant(str(path)).stimulation
    assert s_leg.u_for_current(float(s_ctrl.current_mA(0.5))) == pytest.approx((15 + 0.5 * 55 - 25) / 45)
    assert s_leg.u_for_current(20.0) == 0.0 and s_leg.u_for_current(90.0) == 1.0
    res = fesmpc.run_protocol("regulation", "P1", plant_participant=str(path))
    ref = shared_run("regulation", "P1")
    # a higher threshold: the same commands move the leg less, so the controller commands more current
    assert res.metrics.rms_current_mA > ref.metrics.rms_current_mA


def test_a_plant_participant_with_a_rig_is_refused():
    with pytest.raises(InputError, match="`plant_participant` sets the simulated leg"):
        RunConfig(rig="udp://127.0.0.1:5005", plant_participant="P2")


def test_cli_plant_participant(shared_run):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "fesmpc.cli",
            "run",
            "regulation",
            "--participant",
            "P1",
            "--plant-participant",
            "P2",
            "--json",
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["ssrms_deg"] == shared_run("regulation", "P1", plant_participant="P2").metrics.ssrms_deg
