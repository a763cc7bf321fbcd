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


class Experimenter:
    """An experimenter who confirms what is shown and sets every phase up at once, noting both."""

    def __init__(self) -> None:
        self.confirmed: list[dict[str, float]] = []
        self.asked: list[int] = []

    def confirm_currents(self, participant, tops_mA):
        self.confirmed.append(dict(tops_mA))

    def set_up(self, index, phase):
        self.asked.append(index)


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

    experimenter = Experimenter()
    watcher = threading.Thread(target=watch)
    watcher.start()
    try:
        result = run(
            RunConfig(protocol=str(tmp_path / "free.toml"), participant="P1", rig=str(tmp_path / "rig.toml")),
            operator=experimenter,
        )
    finally:
        done.set()
        watcher.join()
    assert result.metadata["stop_reason"] == "completed"
    assert result.metadata["plant"] == "rig" and result.metadata["controller"] == "open-loop"
    assert experimenter.confirmed == [{"id-short-dynamic": 40.0}]  # the largest current, confirmed first
    assert experimenter.asked == [0, 1]  # the experimenter was asked before each phase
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
    experimenter = Experimenter()
    with pytest.raises(InputError, match=r"torque"):
        run(
            RunConfig(protocol=str(tmp_path / "locked.toml"), participant="P1", rig=str(tmp_path / "rig.toml")),
            operator=experimenter,
        )
    # refused before the experimenter was asked anything
    assert not sim.stim.stimulating and experimenter.asked == [] and experimenter.confirmed == []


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
            operator=Experimenter(),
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


CONSTANT_21 = """
name = "id-constant-21"
test = "dynamic"
[[phase]]
setup = "free"
duration_s = 2.5
current_mA = [[0.5, 21.0], [2.0, 0.0]]
"""


def test_the_series_records_the_current_the_stimulator_acknowledged_beside_the_requested_one(sim, tmp_path):
    """21 mA requested of the RehaStim 2, whose steps are 2 mA: the device gets 20 mA (rounded down, never
    up), and that is what the series records as delivered, with the 21 mA requested beside it; the fit of an
    identification test sees what the muscle was given."""
    (tmp_path / "c21.toml").write_text(CONSTANT_21)
    result = run(
        RunConfig(protocol=str(tmp_path / "c21.toml"), participant="P1", rig=str(tmp_path / "rig.toml")),
        operator=Experimenter(),
    )
    assert result.metadata["stop_reason"] == "completed"
    s = result.series
    requested = np.nan_to_num(s.current_req_mA, nan=0.0)
    assert set(np.round(requested[requested > 0], 9)) == {21.0}  # all that was asked: 21 mA (or nothing)
    # where 21 mA had been asked for six samples running (an update waits for the stimulation period, 29 ms,
    # and its acknowledgement; on a loaded machine the supervisor may turn a few samples off for a late encoder
    # line), the device has 20
    held = np.convolve(requested > 20.5, np.ones(6), mode="full")[: len(requested)] == 6
    assert held.sum() >= 50
    assert np.all(s.current_mA[held] == 20.0)
    assert set(np.unique(s.current_mA)) <= {0.0, 20.0}  # whole 2 mA steps, never rounded up to 22
    assert np.nanmax(s.current_mA) <= np.nanmax(s.current_req_mA)  # never more than was asked for
    off = s.t >= 2.2
    assert np.all(s.current_mA[off] == 0.0) and np.all(requested[off] == 0.0)
    assert result.metrics.rms_current_mA < 21.0  # the metric is of the delivered current
