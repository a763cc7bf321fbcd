"""Sessions on emulated hardware: the controller in its own process (``fesmpc run --rig RIG.toml``) drives an
emulated RehaStim 2 or P24 and reads an emulated serial encoder, on real pseudo-terminals, coupled through the
simulated leg (:class:`~fesmpc.devices.emulators.device_sim.DeviceSim`, run here so the test can inspect every
frame the driver sent and inject faults while the session runs)."""

from __future__ import annotations

import gc
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fesmpc.devices.emulators.device_sim import DeviceSim
from fesmpc.devices.emulators.p24 import SM4_COMMANDS
from fesmpc.model import KneeModel, load_participant
from fesmpc.runtime.log import read_log
from framecheck import check_sm2_frame, check_sm4_frame

DATA = Path(__file__).parent / "data"
CHECK = {"rehastim2": check_sm2_frame, "p24": check_sm4_frame}
STEP_mA = {"rehastim2": 2.0, "p24": 0.5}


@pytest.fixture(params=["rehastim2", "p24"])
def device(request):
    return request.param


@pytest.fixture
def sim(device, tmp_path):
    with DeviceSim(load_participant("P1"), stimulator=device) as s:
        (tmp_path / "rig.toml").write_text(s.rig_file())
        yield s


def _session(tmp_path: Path, protocol: str, *extra: str) -> subprocess.Popen:
    cmd = [
        sys.executable,
        "-m",
        "fesmpc.cli",
        "run",
        str(DATA / protocol),
        "--participant",
        "P1",
        "--rig",
        str(tmp_path / "rig.toml"),
        "--log",
        str(tmp_path / "s.jsonl"),
        "--json",
        *extra,
    ]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_stimulating(sim: DeviceSim, proc: subprocess.Popen, timeout: float = 30.0) -> float:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if sim.stim.stimulating and any(c > 0 for c in sim.stim.current_mA):
            return time.monotonic()
        if proc.poll() is not None:
            raise AssertionError(f"session ended before stimulating: {proc.communicate()}")
        time.sleep(0.005)
    raise AssertionError("the emulated stimulator never stimulated")


def _steady_offset_bound_deg(device: str) -> float:
    """What the device and sensor explain at 40 deg: the current is rounded down to the device's step (a bias
    of up to one step, which the NMPC without integral action turns into an offset of at most the plant's
    static gain times it), plus one encoder count (360/4000 deg), plus the pulse-rate hold (one pulse period
    of 28.5 ms of a slowly varying command: no steady-state effect)."""
    part = load_participant("P1")
    lin = KneeModel(part.params).linearize(math.radians(40.0))
    gain = float(-np.linalg.solve(lin.A, lin.B)[0, 0])  # steady-state d(theta)/du [rad]
    s = part.stimulation
    du = STEP_mA[device] / (s.I_sat_mA - s.I_thr_mA)
    return math.degrees(abs(gain) * du) + 360.0 / 4000


def test_regulation_matches_the_in_process_leg(sim, device, tmp_path, shared_run):
    proc = _session(tmp_path, "regulation_hw.toml")
    out, err = proc.communicate(timeout=90)
    assert proc.returncode == 0, err
    hw = json.loads(out)
    ref = shared_run(str(DATA / "regulation_hw.toml"), "P1").metrics
    bound = _steady_offset_bound_deg(device)
    assert hw["ssrms_deg"][0] <= ref.ssrms_deg[0] + bound, (hw["ssrms_deg"], ref.ssrms_deg, bound)
    log = read_log(tmp_path / "s.jsonl")
    # the transient and the current are the same movement, sampled at the pulse rate, within 10 %; plus, for
    # the transient, what the samples the supervisor withheld explain (a stale angle on a loaded machine: no
    # stimulation for that sample). Each withheld sample of the rise delays it by up to one period, which
    # changes the error by at most the 40 deg step for that period: at most (40 deg)^2 dt / T on the square of
    # the RMS error over the window's T = 4 s, either way (a delayed rise can also overshoot less).
    t, u = log.series.t, log.series.u
    started = t[np.argmax(u > 0)]
    withheld = int(np.count_nonzero((t >= started) & (t < 5.0) & (u == 0.0)))
    assert withheld <= 25, f"{withheld} samples of the rise without stimulation: the machine did not keep time"
    shift = 40.0 * math.sqrt(withheld * 0.01 / 4.0)
    low, high = (
        0.9 * ref.transient_rms_deg[0] - shift,
        math.hypot(1.1 * ref.transient_rms_deg[0], shift),
    )
    assert low <= hw["transient_rms_deg"][0] <= high, (hw["transient_rms_deg"], ref.transient_rms_deg, withheld)
    assert hw["rms_current_mA"] == pytest.approx(ref.rms_current_mA, rel=0.10)
    # every frame the driver sent passes the independent framing check; no gap near the device's watchdog
    frames = sim.stim.frames
    assert len(frames) > 50
    for f in frames:
        CHECK[device](f.raw)
    assert sim.stim.max_gap_s < 0.6
    assert log.complete and log.metadata["rig_devices"]["stimulation_period_s"] > 0.02
    assert not sim.stim.stimulating and sim.stim.stop_acked  # the stop was sent and acknowledged
    # the log holds the current the device acknowledged (whole device steps) beside the one requested
    step = log.metadata["rig_devices"]["current_step_mA"]
    delivered, requested = log.series.current_mA, log.series.current_req_mA
    assert np.all(np.isfinite(delivered)) and np.allclose(delivered / step, np.round(delivered / step))
    assert np.any(~np.isclose(requested / step, np.round(requested / step)))  # what was asked is not rounded
    assert 0.0 < delivered.max() <= requested.max()


def _fault_session(sim: DeviceSim, tmp_path: Path, kind: str, **kw) -> tuple[dict, float, list]:
    proc = _session(tmp_path, "hold_hw.toml")
    _wait_stimulating(sim, proc)
    time.sleep(1.0)  # well into the session
    t_inject = time.monotonic()
    sim.stim.inject(kind, **kw)
    out, err = proc.communicate(timeout=30)
    return {"rc": proc.returncode, "out": out, "err": err}, t_inject, read_log(tmp_path / "s.jsonl").events


def _stop_times(sim: DeviceSim, device: str, after: float) -> list[float]:
    stop_cmd = 34  # ScienceMode2 StopChannelListMode
    times = []
    for f in sim.stim.frames:
        if f.t_s < after or not f.valid:
            continue
        if device == "rehastim2":
            if check_sm2_frame(f.raw)[1] == stop_cmd:
                times.append(f.t_s)
        elif check_sm4_frame(f.raw)[0] == SM4_COMMANDS["MidLevelStop"]:
            times.append(f.t_s)
    return times


PUSHED = [
    ("rehastim2", "electrode", "device_electrode"),
    ("rehastim2", "emergency_switch", "device_emergency_switch"),
    ("rehastim2", "module", "device_module"),
    ("p24", "electrode", "device_electrode"),
]


@pytest.mark.parametrize("device, kind, event", PUSHED)  # overrides the `device` fixture's parameters
def test_a_device_error_stops_stimulation_and_the_session(sim, device, tmp_path, kind, event):
    res, t_inject, events = _fault_session(sim, tmp_path, kind)
    assert res["rc"] == 3, res["err"]  # stopped early
    kinds = [e["kind"] for e in events]
    assert event in kinds, kinds
    detail = next(e["detail"] for e in events if e["kind"] == event)
    assert "channel 1" in detail or kind != "electrode", detail
    assert not sim.stim.stimulating
    # the driver sent the stop at once: for a pushed error within one control period of the error packet, for a
    # pulled one (P24 channel state) within one period of the answer that carried it
    sent = [f.t_s for f in sim.stim.sent if f.t_s >= t_inject]
    stops = _stop_times(sim, device, t_inject)
    assert stops, "no stop command after the fault"
    fault_on_wire = max(t for t in sent if t <= stops[0])
    # the fault reaches the driver when it reads it: our RehaStim 2 driver looks at the port every 2 ms; the
    # science-mode-4 library, under the P24 driver, every 10 ms. From there the stop is sent within one control
    # period (10 ms).
    read_delay = {"rehastim2": 0.002, "p24": 0.010}[device]
    assert stops[0] - fault_on_wire < read_delay + 0.010, stops[0] - fault_on_wire


@pytest.mark.parametrize("kind", ["error_ack", "no_ack", "late_ack", "silent"])
def test_a_refused_or_missing_acknowledgement_stops_the_session(sim, device, tmp_path, kind):
    res, t_inject, events = _fault_session(sim, tmp_path, kind)
    assert res["rc"] == 3, res["err"]
    device_events = [e for e in events if e["kind"].startswith("device_")]
    assert device_events, [e["kind"] for e in events]
    expected = "device_error_ack" if kind == "error_ack" else "device_no_ack"
    assert device_events[0]["kind"] == expected, device_events
    assert any(
        e["kind"] in ("stop_not_acknowledged", "rig_stop_not_acknowledged", "rig_stimulator_stopped") for e in events
    )
    # stimulation ends: by the stop command, or (a device that no longer listens) by its own watchdog
    end = time.monotonic() + 2.5
    while sim.stim.stimulating and time.monotonic() < end:
        time.sleep(0.01)
    assert not sim.stim.stimulating


def test_sigkill_of_the_controller_leaves_the_device_to_its_watchdog(sim, device, tmp_path):
    proc = _session(tmp_path, "hold_hw.toml")
    _wait_stimulating(sim, proc)
    time.sleep(0.5)
    proc.kill()
    t_kill = time.monotonic()
    proc.wait(5)
    watchdog = 1.2 if device == "rehastim2" else 2.0
    while sim.stim.stimulating and time.monotonic() < t_kill + watchdog + 1.0:
        time.sleep(0.01)
    assert not sim.stim.stimulating and sim.stim.watchdog_tripped
    assert time.monotonic() - t_kill < watchdog + 1.0
    assert read_log(tmp_path / "s.jsonl").series.t.size > 0  # the log reads back up to its last flush


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_and_ctrl_c_send_the_stop_and_get_it_acknowledged(sim, device, tmp_path, sig):
    proc = _session(tmp_path, "hold_hw.toml")
    _wait_stimulating(sim, proc)
    time.sleep(0.5)
    t_sig = time.monotonic()
    os.kill(proc.pid, sig)
    proc.communicate(timeout=10)
    assert proc.returncode in (130, 143), proc.returncode
    assert sim.stim.stop_acked and not sim.stim.stimulating
    stops = _stop_times(sim, device, t_sig)
    assert stops and stops[0] - t_sig < 0.5, "no prompt stop command after the signal"
    # stimulation ended by that stop, not by the device's watchdog (which may trip later, the port closed)
    assert sim.stim.current_changes[-1][0] <= stops[0] + 0.05
    log = read_log(tmp_path / "s.jsonl")
    assert log.complete and "emergency stop" in log.summary["stop_reason"]
    assert any(e["kind"] == "rig_stimulator_stopped" for e in log.events)


def test_the_emulated_devices_are_not_stalled_by_their_hosts_garbage_collector():
    # the emulators share the test process: its full collections (60-90 ms with the objects a test run piles
    # up) would hold the emulated stimulator past its 100 ms acknowledgement deadline, as no real device is
    assert gc.isenabled()
    with DeviceSim(load_participant("P1"), stimulator="p24"):
        assert not gc.isenabled()
        with DeviceSim(load_participant("P1")):  # one inside another leaves it paused for the outer one
            assert not gc.isenabled()
        assert not gc.isenabled()
    assert gc.isenabled()
