"""``fesmpc run --lsl``: the session's samples and events reach a real LSL inlet on the loopback."""

from __future__ import annotations

import math
import threading
import time
import uuid

import numpy as np
import pylsl

from fesmpc.control.constant import ConstantStimulation
from fesmpc.control.reference import ReferenceSchedule, ReferenceTrajectory
from fesmpc.estimation import StateEstimator
from fesmpc.model import KneeModel, load_participant
from fesmpc.plant import SimulatedLeg
from fesmpc.runtime.loop import SessionOptions, run_session
from fesmpc.runtime.rig import SimulatedRig
from fesmpc.runtime.taps import LSL_CHANNELS, LslTap


class _Broken:
    def sample(self, k, row):
        raise RuntimeError("tap broke")

    def event(self, e): ...

    def close(self): ...


def test_samples_and_events_reach_an_inlet_and_a_broken_tap_changes_nothing():
    p1 = load_participant("P1")
    name = f"fesmpc-test-{uuid.uuid4().hex[:8]}"
    tap = LslTap(name)
    got: dict[str, list] = {"samples": [], "markers": []}
    ready, done = threading.Event(), threading.Event()

    def consume():
        data = pylsl.StreamInlet(pylsl.resolve_byprop("name", name, timeout=5)[0], max_buflen=10)
        marks = pylsl.StreamInlet(pylsl.resolve_byprop("name", name + "_events", timeout=5)[0])
        data.open_stream(timeout=5)
        marks.open_stream(timeout=5)
        ready.set()
        # pull until the session has ended and nothing more arrives (not until a fixed deadline: on a loaded
        # machine the session's set-up alone can take seconds, and a deadline then cut off the last chunk)
        hard_end = time.monotonic() + 60
        while time.monotonic() < hard_end and len(got["samples"]) < 300:
            chunk, _ = data.pull_chunk(timeout=0.2)
            got["samples"] += chunk
            m, _ = marks.pull_chunk(timeout=0.0)
            got["markers"] += [x[0] for x in m]
            if done.is_set() and not chunk:
                break
        m, _ = marks.pull_chunk(timeout=0.5)
        got["markers"] += [x[0] for x in m]

    th = threading.Thread(target=consume)
    th.start()
    assert ready.wait(10)
    model = KneeModel(p1.params)
    ref = ReferenceTrajectory(model, ReferenceSchedule.from_degrees([(0, 40)]), 0.01, 300, 50)
    rec = run_session(
        SimulatedRig(SimulatedLeg(p1.params)),
        StateEstimator(p1.params.Ta, 0.01, 0.02),
        ConstantStimulation(0.9),
        ref,
        300,
        p1.stimulation,
        taps=[tap, _Broken()],
        options=SessionOptions(realtime=True),
    )
    done.set()
    th.join(30)
    assert rec.completed
    samples = np.array(got["samples"])
    assert samples.shape == (300, len(LSL_CHANNELS))
    assert np.allclose(samples[:, 0], np.rad2deg(rec.series.theta))  # angle [deg]
    assert np.allclose(samples[:, 2], rec.series.current_mA)  # current [mA]
    assert np.allclose(samples[:, 1], 40.0)  # reference [deg]
    # the slew limit of the first ramp and the dropped tap are markers, in order
    assert any(m.startswith("slew_limit: ") for m in got["markers"])
    assert any(m.startswith("tap_failed: _Broken: RuntimeError: tap broke") for m in got["markers"])
    assert math.isfinite(rec.series.theta[-1])


def test_devices_lists_a_visible_lsl_stream_and_the_serial_ports():
    import json
    import subprocess
    import sys

    name = f"fesmpc-devices-{uuid.uuid4().hex[:8]}"
    outlet = pylsl.StreamOutlet(pylsl.StreamInfo(name, "Angle", 1, 100, "float32", name))
    r = subprocess.run(
        [sys.executable, "-m", "fesmpc.cli", "devices", "--json", "--lsl-timeout-s", "2"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert any(s.get("name") == name for s in d["lsl_streams"]), d["lsl_streams"]
    from serial.tools import list_ports

    assert [p["port"] for p in d["serial_ports"]] == [p.device for p in list_ports.comports()]
    del outlet
