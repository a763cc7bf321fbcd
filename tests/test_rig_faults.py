"""Real processes and sockets on localhost: a rig-sim process and a controller, with faults injected.

Each test checks that stimulation goes to zero (or the fallback takes over) within the stated time, that the
event is logged, and that no flushed sample is lost. The rig-sim's --trace file records what the stimulator
actually applied at every tick.
"""

import json
import math
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from fesmpc.control.constant import ConstantStimulation
from fesmpc.control.reference import ReferenceSchedule, ReferenceTrajectory
from fesmpc.estimation import StateEstimator
from fesmpc.experiments.run import RunConfig, run
from fesmpc.model import KneeModel
from fesmpc.runtime.log import read_log
from fesmpc.runtime.loop import SessionOptions, run_session
from fesmpc.runtime.udp import UdpRig
from fesmpc.runtime.wire import HEADER, MsgType

SHORT = str(Path(__file__).with_name("data") / "short.toml")
DT = 0.01


class RigSim:
    """A rig-sim child process on an ephemeral localhost port, with a trace of the applied stimulation."""

    def __init__(self, tmp_path, *extra):
        self.trace = tmp_path / "trace.csv"
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "fesmpc.runtime.rigsim",
                "--listen",
                "127.0.0.1:0",
                "--participant",
                "P1",
                "--trace",
                str(self.trace),
                "--quiet",
                *extra,
            ],
            stdout=subprocess.PIPE,
            text=True,
        )
        line = self.proc.stdout.readline()
        assert line.startswith("rig-sim listening on "), line
        self.port = int(line.rsplit(":", 1)[1])
        self.url = f"udp://127.0.0.1:{self.port}"

    def applied(self):
        """(tick, monotonic time [s], applied u, watchdog) rows of the trace so far."""
        rows = [l.split(",") for l in self.trace.read_text().splitlines() if l.count(",") == 3]
        return np.array(rows, dtype=float).reshape(-1, 4)

    def stop_stats(self):
        """Stop the rig and return the counters it prints last (commands, late commands, ...)."""
        return json.loads(self.stop().strip().splitlines()[-1].split(" ", 2)[2])

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                out, _ = self.proc.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                out, _ = self.proc.communicate()
            return out
        return ""


@pytest.fixture
def rigsim(tmp_path):
    sim = RigSim(tmp_path)
    yield sim
    sim.stop()
    sim.proc.kill()


class FaultProxy:
    """UDP proxy between controller and rig that tampers with SENSOR datagrams of chosen samples."""

    def __init__(self, rig_port, faults):
        # offset from the first sample -> "drop" | "delay" | "nan" | "spike" | "freeze" | "garble" | "version"
        self.faults = faults
        self.rig = ("127.0.0.1", rig_port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.client = None
        self.first = None
        self.last_sensor = None
        self.done = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self.done:
            try:
                data, addr = self.sock.recvfrom(2048)
            except TimeoutError:
                continue
            except OSError:
                return
            if addr != self.rig:
                self.client = addr
                self.sock.sendto(data, self.rig)
                continue
            if self.client is None:
                continue
            if len(data) >= HEADER.size and data[5] == MsgType.SENSOR:
                sample = struct.unpack_from("<I", data, HEADER.size)[0]
                if self.first is None:
                    self.first = sample
                kind = self.faults.get(sample - self.first)
                if kind == "drop":
                    continue
                if kind == "delay":
                    threading.Timer(0.05, self._send_late, (data, self.client)).start()
                    continue
                if kind in ("nan", "spike"):
                    angle = struct.unpack_from("<d", data, HEADER.size + 12)[0]
                    new = math.nan if kind == "nan" else angle + 0.8
                    data = data[: HEADER.size + 12] + struct.pack("<d", new) + data[HEADER.size + 20 :]
                if kind == "freeze" and self.last_sensor is not None:
                    data = self.last_sensor
                if kind == "garble":
                    data = data[:30]
                if kind == "version":
                    data = data[:4] + bytes([3]) + data[5:]  # a version neither side speaks
                self.last_sensor = data
            self.sock.sendto(data, self.client)

    def _send_late(self, data, addr):
        try:
            self.sock.sendto(data, addr)
        except OSError:  # the proxy was closed meanwhile (the session ended): the datagram is lost
            pass

    def close(self):
        self.done = True
        self.thread.join(1.0)  # out of its receive within the socket's 0.05 s timeout, before the socket closes
        self.sock.close()


def _session(url, controller, n=300, fallback=None, log=None):
    from fesmpc.model import load_participant

    p1 = load_participant("P1")
    model = KneeModel(p1.params)
    ref = ReferenceTrajectory(model, ReferenceSchedule.from_degrees([(0, 40)]), DT, n, 50)
    rig = UdpRig(url, read_timeout_s=1.5 * DT)
    try:
        return rig, run_session(
            rig,
            StateEstimator(p1.params.Ta, DT, 0.02),
            controller,
            ref,
            n,
            p1.stimulation,
            fallback=fallback,
            log=log,
            options=SessionOptions(sync_to_rig=True),
        )
    finally:
        rig.close()


def test_udp_session_gives_the_in_process_metrics(rigsim):
    over_udp = run(RunConfig(protocol=SHORT, participant="P1", rig=rigsim.url))
    in_process = run(RunConfig(protocol=SHORT, participant="P1"))
    stats = rigsim.stop_stats()
    # a loaded machine delays samples: a command the rig applied a tick late, a sample the supervisor withheld
    # (a stale angle: no stimulation for it; the row then repeats the last sample number) or one the session
    # never saw (its datagram late past the next: the rig applied the previous command once more). Each shifts
    # the movement by at most one period, which moves the angle by at most its fastest rate in the window
    # times the period, and the RMS error over the window no further than that (triangle inequality). Not
    # more than 2 % of the samples may be delayed so.
    s_udp, s_ref = over_udp.series, in_process.series
    k_udp = np.round(s_udp.t / 0.01).astype(int)  # the samples the session ran, by the rig's sample number
    assert np.all(np.diff(k_udp) >= 0) and k_udp[-1] < len(s_ref.t)
    missing = len(s_ref.t) - len(set(k_udp.tolist()))
    repeated = len(k_udp) - len(set(k_udp.tolist()))
    withheld = int(np.count_nonzero((s_udp.u == 0.0) & (s_ref.u[k_udp] > 0.0)))
    delayed = stats["commands_late"] + withheld + missing + repeated
    if delayed == 0:  # every sample and command in time: the same trajectory
        assert np.allclose(s_udp.theta, s_ref.theta, atol=1e-9)
    assert delayed <= 0.02 * len(s_ref.t), (stats, withheld, missing)
    rate = np.abs(np.diff(np.degrees(s_ref.theta), prepend=np.degrees(s_ref.theta[0])))  # deg per period

    def bound(t0: float, t1: float) -> float:
        return 0.05 + delayed * float(np.max(rate[(s_ref.t >= t0 - 0.1) & (s_ref.t <= t1)]))

    for metric, (t0, t1) in (("ssrms_deg", (2.0, 4.0)), ("transient_rms_deg", (0.5, 2.0))):  # short.toml's windows
        got, want = getattr(over_udp.metrics, metric)[0], getattr(in_process.metrics, metric)[0]
        assert got == pytest.approx(want, abs=bound(t0, t1)), (metric, stats, withheld, missing)
    # a loaded machine misses a deadline now and then (timing belongs to the benchmarks): each one is an
    # event of the log, and they are rare enough that the metrics above hold
    missed = [e for e in over_udp.events if e["kind"] == "deadline_missed"]
    assert over_udp.metadata["timing"]["overruns"] == len(missed) <= 0.02 * len(over_udp.series.t)


@pytest.mark.parametrize("fault", ["drop", "delay", "nan", "spike", "freeze"])
def test_sensor_faults_turn_stimulation_off_within_one_sample(rigsim, fault):
    proxy = FaultProxy(rigsim.port, {100: fault, 101: fault})
    try:
        rig, rec = _session(f"udp://127.0.0.1:{proxy.port}", ConstantStimulation(0.3), n=250)
    finally:
        proxy.close()
    assert rec.completed, rec.stop_reason
    s = rec.series
    k = np.round(s.t / DT).astype(int)
    # the controller sent no stimulation for the faulty samples (and the following recovery samples)
    bad = (k >= 100) & (k <= 103)
    assert bad.any() and np.all(s.u[bad] == 0.0)
    # ... and stimulated before it: everywhere from sample 11 on, except where this shared machine itself
    # stalled a sample past the read timeout (a real stale reading, handled like any other: off, then 5 good
    # readings before stimulating again)
    early = [e for e in rec.events if e.kind.startswith("sensor_") and e.k < 100]
    assert all(e.kind == "sensor_stale" for e in early), early
    on = (k > 10) & (k < 100)
    for e in early:
        on &= ~((k >= e.k) & (k <= e.k + 12))
    assert np.all(s.u[on] > 0) and on.sum() > 60
    kinds = {e.kind for e in rec.events}
    assert kinds & {"sensor_stale", "sensor_invalid", "sensor_implausible", "sensor_frozen"}, kinds
    # and the stimulator applied zero within one tick of the fault
    tr = rigsim.applied()
    first = int(tr[np.argmax(tr[:, 2] > 0), 0])  # first tick with stimulation
    window = tr[(tr[:, 0] >= first + 100) & (tr[:, 0] <= first + 103)]
    assert np.any(window[:, 2] == 0.0)


def test_controller_that_raises_stops_stimulation(rigsim):
    class Raising(ConstantStimulation):
        def step(self, x, k):
            if k >= 100:
                raise RuntimeError("boom")
            return 0.3

    rig, rec = _session(rigsim.url, Raising(0.3))
    assert not rec.completed and "controller failure" in rec.stop_reason
    time.sleep(0.05)
    tr = rigsim.applied()
    on = tr[tr[:, 2] > 0]
    assert len(on) > 50
    after = tr[tr[:, 0] > on[-1, 0]]
    assert len(after) and np.all(after[:, 2] == 0.0)  # off from the tick after the failure, and stays off
    # at the rig: off at the next tick, or one tick later per command that reached it after its tick's deadline
    # (a loaded machine; each is counted by the rig)
    stats = rigsim.stop_stats()
    assert after[0, 1] - on[-1, 1] < (2.5 + stats["commands_late"]) * DT, stats


def test_overrunning_controller_falls_back_to_pid(rigsim):
    from fesmpc.control.pid import PID
    from fesmpc.model import load_participant

    class Slow(ConstantStimulation):
        def step(self, x, k):
            if k >= 100:
                time.sleep(0.025)
            return 0.3

    rig, rec = _session(rigsim.url, Slow(0.3), n=300, fallback=PID.for_participant(load_participant("P1")))
    assert rec.completed
    assert sum(e.kind == "deadline_missed" for e in rec.events) >= 5
    assert any("switching to the fallback" in e.detail for e in rec.events)


def test_malformed_datagrams_are_events_not_crashes(rigsim):
    proxy = FaultProxy(rigsim.port, {50: "garble", 51: "version"})
    try:
        rig, rec = _session(f"udp://127.0.0.1:{proxy.port}", ConstantStimulation(0.3), n=150)
    finally:
        proxy.close()
    assert rec.completed, rec.stop_reason
    malformed = [e for e in rec.events if e.kind == "rig_malformed"]
    assert len(malformed) == 2, [e.kind for e in rec.events]
    assert "unsupported version 3" in malformed[1].detail
    # the two samples never arrived: stimulation was off for them, then control resumed, off again only where
    # this shared machine itself stalled a sample past the read timeout (a stale reading: off, then 5 good
    # readings before stimulating again)
    k = np.round(rec.series.t / DT).astype(int)
    u = rec.series.u
    assert np.all(u[(k >= 50) & (k <= 52)] == 0.0)
    later = k > 60
    for e in rec.events:
        if e.kind == "sensor_stale" and e.k > 55:
            later &= ~((k >= e.k) & (k <= e.k + 12))
    assert later.sum() > 60 and np.all(u[later] > 0), [(e.k, e.kind) for e in rec.events]


def _controller_process(tmp_path, url):
    log = tmp_path / "session.log"
    proc = subprocess.Popen(
        [sys.executable, "-m", "fesmpc.cli", "run", SHORT.replace("short", "short"), "--rig", url, "--log", str(log)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if log.exists() and log.read_text().count('"sample"') >= 150:
            return proc, log
        time.sleep(0.02)
    proc.kill()
    raise AssertionError("controller process did not start")


def test_sigterm_of_the_controller_process(rigsim, tmp_path):
    proc, log = _controller_process(tmp_path, rigsim.url)
    t_kill = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 143, err
    assert "stimulation is off" in err
    time.sleep(0.05)
    tr = rigsim.applied()
    after = tr[tr[:, 1] > t_kill + 2.5 * DT]
    assert len(after) and np.all(after[:, 2] == 0.0)
    back = read_log(log)
    assert back.complete and "SIGTERM" in back.summary["stop_reason"]
    assert len(back.series) >= 150


def test_sigkill_of_the_controller_process(rigsim, tmp_path):
    proc, log = _controller_process(tmp_path, rigsim.url)
    seen = log.read_text().count('"sample"')
    proc.kill()
    t_kill = time.monotonic()
    proc.wait(timeout=10)
    time.sleep(0.3)
    tr = rigsim.applied()
    # the rig's watchdog (0.1 s) turned the stimulation off by itself
    after = tr[tr[:, 1] > t_kill + 0.1 + 2 * DT]
    assert len(after) and np.all(after[:, 2] == 0.0) and after[-1, 3] == 1
    back = read_log(log)
    assert not back.complete and len(back.series) >= seen  # nothing flushed was lost


def test_death_of_the_rig_sim(rigsim, tmp_path):
    proc, log = _controller_process(tmp_path, rigsim.url)
    rigsim.proc.kill()
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 3, err  # stopped early, with stimulation off
    back = read_log(log)
    kinds = [e["kind"] for e in back.events]
    assert "sensor_stale" in kinds and "abort" in kinds
    s = back.series
    # the run of stale readings that ended in the abort (the supervisor logs the first of each run; a loaded
    # machine may have had an isolated stale sample before, which got no stimulation either)
    abort = next(e["k"] for e in back.events if e["kind"] == "abort")
    first_stale = max(e["k"] for e in back.events if e["kind"] == "sensor_stale" and e["k"] <= abort)
    k = np.round(s.t / DT).astype(int)
    assert np.all(s.u[k >= first_stale] == 0.0)
    assert np.all(s.u[np.isin(k, [e["k"] for e in back.events if e["kind"] == "sensor_stale"])] == 0.0)


def test_rig_that_does_not_answer(tmp_path):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))  # a port that swallows datagrams and never answers
    try:
        r = subprocess.run(
            [sys.executable, "-m", "fesmpc.cli", "run", SHORT, "--rig", f"udp://127.0.0.1:{s.getsockname()[1]}"],
            capture_output=True,
            text=True,
            timeout=60,
        )
    finally:
        s.close()
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "did not answer" in r.stderr or "no answer" in r.stderr or "not answer" in r.stderr, r.stderr
