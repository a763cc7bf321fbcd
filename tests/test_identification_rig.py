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
        result = run(RunConfig(protocol=str(tmp_path / "free.toml"), participant="P1", rig=str(tmp_path / "rig.toml")),
                     operator=lambda i, phase: asked.append(i))
    finally:
        done.set()
        watcher.join()
    assert result.metadata["stop_reason"] == "completed"
    assert result.metadata["plant"] == "rig" and result.metadata["controller"] == "open-loop"
    assert asked == [0]  # the experimenter was asked to set the leg up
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
    with pytest.raises(InputError, match=r"torque"):
        run(RunConfig(protocol=str(tmp_path / "locked.toml"), participant="P1", rig=str(tmp_path / "rig.toml")))
    assert not sim.stim.stimulating
