"""An identification test on a rig: the emulated RehaStim 2 and serial encoder on pseudo-terminals, coupled
through the simulated leg (:class:`~fesmpc.devices.emulators.device_sim.DeviceSim`), driven by the same phases
as on the in-process leg, with the experimenter asked before each phase."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from fesmpc.devices.emulators.device_sim import DeviceSim
from fesmpc.errors import InputError
from fesmpc.experiments.run import RunConfig, run
from fesmpc.model import load_participant

FREE = """
name = "id-short-dynamic"
test = "dynamic"
[[phase]]
setup = "free"
duration_s = 3.0
current_mA = [[0.5, 8.0], [1.0, 40.0], [2.2, 0.0]]
[[phase]]
setup = "free"
duration_s = 1.5
current_mA = [[0.2, 30.0], [1.0, 0.0]]
"""
LOCKED = """
name = "id-short-activation"
test = "activation"
[[phase]]
setup = "locked"
angle_deg = 40.0
duration_s = 2.0
current_mA = [[0.5, 30.0], [1.5, 0.0]]
"""


@pytest.fixture
def sim(tmp_path):
    with DeviceSim(load_participant("P1"), stimulator="rehastim2") as s:
        (tmp_path / "rig.toml").write_text(s.rig_file())
        yield s


def test_a_free_leg_test_runs_on_the_rig_with_currents_below_the_threshold(sim, tmp_path):
    (tmp_path / "free.toml").write_text(FREE)
    seen: list[float] = []
    done = threading.Event()

    def watch() -> None:  # what the emulated stimulator is set to, as the test runs
        while not done.is_set():
            seen.append(float(sim.stim.current_mA[0]) if sim.stim.stimulating else 0.0)
            time.sleep(0.002)

    asked: list[int] = []
    watcher = threading.Thread(target=watch)
    watcher.start()
    try:
        result = run(
            RunConfig(protocol=str(tmp_path / "free.toml"), participant="P1", rig=str(tmp_path / "rig.toml")),
            operator=lambda i, phase: asked.append(i),
        )
    finally:
        done.set()
        watcher.join()
    assert result.metadata["stop_reason"] == "completed"
    assert result.metadata["plant"] == "rig" and result.metadata["controller"] == "open-loop"
    assert asked == [0, 1]  # the experimenter was asked before each phase (each on its own stimulator session)
    phases = result.metadata["identification"]["phases"]
    assert [(p["start_s"], p["end_s"]) for p in phases] == [(0.0, 3.0), (3.0, 4.5)]
    assert np.any(np.isclose(result.series.current_mA[result.series.t >= 3.0], 30.0))
    seen_arr = np.array(seen)
    # 8 mA is below P1's threshold (15 mA): a participant's own u could not express it; the device got it
    assert np.any(np.isclose(seen_arr, 8.0)) and np.any(np.isclose(seen_arr, 40.0))
    assert seen_arr.max() <= load_participant("P1").stimulation.I_max_mA
    assert not sim.stim.stimulating or sim.stim.current_mA[0] == 0  # off at the end
    s = result.series
    assert np.nanmax(s.current_mA) == pytest.approx(40.0)
    rest = np.nanmedian(np.rad2deg(s.theta[s.t < 0.5]))
    assert rest - np.nanmin(np.rad2deg(s.theta)) > 10.0  # 40 mA extended the leg on the emulated rig


def test_a_locked_test_needs_the_rigs_torque_channel(sim, tmp_path):
    (tmp_path / "locked.toml").write_text(LOCKED)
    asked: list[int] = []
    with pytest.raises(InputError, match=r"torque"):
        run(
            RunConfig(protocol=str(tmp_path / "locked.toml"), participant="P1", rig=str(tmp_path / "rig.toml")),
            operator=lambda i, phase: asked.append(i),
        )
    assert not sim.stim.stimulating and asked == []  # refused before the experimenter was asked anything


def test_a_rig_without_an_operator_or_above_its_limit_is_refused(sim, tmp_path):
    (tmp_path / "free.toml").write_text(FREE)
    with pytest.raises(InputError, match=r"experimenter"):
        run(RunConfig(protocol=str(tmp_path / "free.toml"), participant="P1", rig=str(tmp_path / "rig.toml")))
    (tmp_path / "low.toml").write_text(
        (tmp_path / "rig.toml").read_text().replace("[angle]", "current_limit_mA = 30\n\n[angle]")
    )
    with pytest.raises(InputError, match=r"40 mA, above rig file .* limit 30 mA"):
        run(
            RunConfig(protocol=str(tmp_path / "free.toml"), participant="P1", rig=str(tmp_path / "low.toml")),
            operator=lambda i, phase: None,
        )
    assert not sim.stim.stimulating


def test_the_command_line_needs_an_experimenter_at_a_terminal(sim, tmp_path, capsys):
    """On a rig, `collect-id` and `run id-...` ask before each phase and have the largest current confirmed:
    without a terminal (stdin piped or closed, as under pytest) they refuse before anything is stimulated."""
    from fesmpc import cli

    rc = cli.main(
        [
            "collect-id",
            "--participant",
            "P1",
            "--rig",
            str(tmp_path / "rig.toml"),
            "--tests",
            "dynamic",
            "--out",
            str(tmp_path / "battery"),
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "run them from a terminal" in err
    assert not (tmp_path / "battery").exists() and not sim.stim.stimulating
    (tmp_path / "free.toml").write_text(FREE)
    rc = cli.main(["run", str(tmp_path / "free.toml"), "--participant", "P1", "--rig", str(tmp_path / "rig.toml")])
    assert rc == 2 and "run them from a terminal" in capsys.readouterr().err
