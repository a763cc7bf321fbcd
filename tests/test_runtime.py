"""The session loop's pacing, safety supervisor and crash-safe log (in process, with a fake clock)."""

import math
import signal
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest

from fesmpc.control.base import StepInfo
from fesmpc.control.constant import ConstantStimulation
from fesmpc.control.nmpc import NMPC
from fesmpc.control.pid import PID
from fesmpc.control.reference import ReferenceSchedule, ReferenceTrajectory
from fesmpc.estimation import StateEstimator
from fesmpc.model import KneeModel
from fesmpc.plant import SimulatedLeg
from fesmpc.runtime.clock import FakeClock, LoopTimer, OverrunPolicy
from fesmpc.runtime.log import SessionLog, log_to_result, read_log
from fesmpc.runtime.loop import EmergencyStop, SessionOptions, run_session
from fesmpc.runtime.rig import SimulatedRig
from fesmpc.runtime.safety import Supervisor, SupervisorConfig
from fesmpc.runtime.stops import StopCause

DEG = math.pi / 180


class FaultyRig(SimulatedRig):
    """The simulated leg with injected sensor faults at given samples; records every command."""

    def __init__(self, leg, faults=None):
        super().__init__(leg)
        self.faults = faults or {}
        self.k = 0
        self.sent = []
        self.last = None

    def read(self):
        r = self.leg.read()
        kind = self.faults.get(self.k)
        if kind == "nan":
            r = replace(r, angle_rad=math.nan)
        elif kind == "spike":
            r = replace(r, angle_rad=r.angle_rad + 0.8)
        elif kind == "stale":
            r = replace(self.last, fresh=False)
        elif kind == "frozen":
            r = replace(self.last)
        self.last = r if kind is None else self.last
        self.k += 1
        return r

    def write(self, u, current_mA):
        self.sent.append(u)
        super().write(u, current_mA)


class Raising:
    name = "raising"
    dt = 0.01

    def __init__(self, at, value=None):
        self.at, self.value = at, value

    def reset(self): ...

    def set_reference(self, ref): ...

    def warmup(self): ...

    def info(self):
        return StepInfo()

    def step(self, x, k):
        if k >= self.at:
            if self.value is None:
                raise RuntimeError("solver blew up")
            return self.value
        return 0.3


class Slow(Raising):
    def __init__(self, clock, at, extra_s):
        super().__init__(at)
        self.clock, self.extra = clock, extra_s
        self.until = math.inf  # the last slow sample

    def step(self, x, k):
        if self.at <= k <= self.until:
            self.clock.advance(self.extra)
        return 0.3


def _setup(p1, n=300, start=0.0):
    model = KneeModel(p1.params)
    ref = ReferenceTrajectory(
        model, ReferenceSchedule.from_degrees([(0, None), (start, 40)] if start else [(0, 40)]), 0.01, n, 50
    )
    return model, ref, StateEstimator(p1.params.Ta, 0.01, 0.02)


@pytest.mark.parametrize("fault", ["nan", "spike", "stale", "frozen"])
def test_bad_reading_turns_stimulation_off_within_one_sample(p1, fault):
    model, ref, est = _setup(p1)
    rig = FaultyRig(SimulatedLeg(p1.params), {100: fault, 101: fault})
    rec = run_session(rig, est, ConstantStimulation(0.3), ref, 200, p1.stimulation)
    assert rec.completed
    assert rig.sent[99] == pytest.approx(0.3) and rig.sent[100] == 0.0 and rig.sent[101] == 0.0
    # control resumes only after the recovery samples
    assert all(u == 0.0 for u in rig.sent[102:107]) and rig.sent[107] > 0
    kinds = {"nan": "sensor_invalid", "spike": "sensor_implausible", "stale": "sensor_stale", "frozen": "sensor_frozen"}
    ev = [e for e in rec.events if e.kind == kinds[fault]]
    assert ev and ev[0].k == 100 and "stimulation off" in ev[0].detail


def test_persistent_sensor_loss_stops_the_session(p1):
    model, ref, est = _setup(p1)
    rig = FaultyRig(SimulatedLeg(p1.params), {k: "nan" for k in range(50, 300)})
    rec = run_session(rig, est, ConstantStimulation(0.3), ref, 300, p1.stimulation)
    assert not rec.completed and "bad sensor readings in a row" in rec.stop_reason
    assert len(rig.sent) == 99 and rig.stimulating is False  # the 50th bad reading (k = 99) stops it
    assert rec.events[-1].kind == "abort"


@pytest.mark.parametrize(
    "value, reason",
    [
        (None, "raised RuntimeError: solver blew up"),
        (math.nan, "returned nan"),
        (1.5, "returned 1.5, outside [0, 1]"),
        (-0.2, "outside [0, 1]"),
    ],
)
def test_controller_failure_stops_or_falls_back(p1, value, reason):
    model, ref, est = _setup(p1)
    rig = FaultyRig(SimulatedLeg(p1.params))
    rec = run_session(rig, est, Raising(at=50, value=value), ref, 200, p1.stimulation)
    assert not rec.completed and len(rig.sent) == 50 and rig.stimulating is False  # stopped at k = 50
    assert any(e.kind == "controller_failure" and reason in e.detail for e in rec.events)
    # with a fallback the session goes on under the PID
    rig = FaultyRig(SimulatedLeg(p1.params))
    rec = run_session(rig, est, Raising(at=50, value=value), ref, 200, p1.stimulation, fallback=PID.for_participant(p1))
    assert rec.completed and rig.sent[50] == 0.0 and max(rig.sent[60:]) > 0.0
    assert any("switching to the fallback" in e.detail for e in rec.events)


class SignalledDuringStep(Raising):
    """The SIGTERM lands while the controller computes sample ``at`` (the likeliest place on a busy loop: the
    step is most of a sample's time)."""

    def step(self, x, k):
        if k == self.at:
            signal.raise_signal(signal.SIGTERM)  # the handler runs at once, inside this step
            sum(range(1000))
        return 0.3


def test_a_sigterm_during_the_controllers_step_is_an_emergency_stop_not_a_controller_failure(p1):
    model, ref, est = _setup(p1)
    rig = FaultyRig(SimulatedLeg(p1.params))
    with pytest.raises(EmergencyStop) as info:
        run_session(rig, est, SignalledDuringStep(at=50), ref, 200, p1.stimulation, fallback=PID.for_participant(p1))
    assert info.value.cause is StopCause.SIGTERM
    # the sample in progress is the last one: its command went out, then the stop; no fallback took over
    assert len(rig.sent) == 51 and rig.stimulating is False
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the session's handler is gone again


def test_current_limit_and_slew(p1):
    model, ref, est = _setup(p1)
    rig = FaultyRig(SimulatedLeg(p1.params))
    sup = Supervisor(SupervisorConfig(u_max=0.5, max_rise_per_s=20.0), dt=0.01)
    rec = run_session(rig, est, ConstantStimulation(0.9), ref, 50, p1.stimulation, supervisor=sup)
    sent = np.array(rig.sent)
    assert sent.max() == 0.5
    assert np.all(np.diff(np.r_[0.0, sent]) <= 0.2 + 1e-12)  # 20/s at 100 Hz
    assert sent[0] == pytest.approx(0.2)
    assert p1.current_mA(sent).max() <= p1.current_mA(0.5) + 1e-9
    assert any(e.kind == "current_limit" for e in rec.events)


class Steps:
    """Commands 0.9 for samples [0, 30), 0 for [30, 40), then 0.9 again: two slew-limited ramps."""

    name = "steps"
    dt = 0.01

    def reset(self): ...

    def warmup(self): ...

    def set_reference(self, ref): ...

    def info(self):
        return StepInfo()

    def step(self, x, k):
        return 0.0 if 30 <= k < 40 else 0.9


def test_slew_limit_is_reported_once_per_ramp(p1):
    model, ref, est = _setup(p1)
    rig = FaultyRig(SimulatedLeg(p1.params))
    sup = Supervisor(SupervisorConfig(max_rise_per_s=2.0), dt=0.01)  # 0 to 0.9 takes 45 samples
    rec = run_session(rig, est, Steps(), ref, 60, p1.stimulation, supervisor=sup)
    sent = np.array(rig.sent)
    assert np.all(np.diff(np.r_[0.0, sent]) <= 0.02 + 1e-12)
    slew = [e for e in rec.events if e.kind == "slew_limit"]
    assert [e.k for e in slew] == [0, 40]  # 30 limited samples are one event; the second ramp is another
    assert "2/s" in slew[0].detail and "0.0200" in slew[0].detail


def test_angle_guard(p1):
    model, ref, est = _setup(p1)
    leg = SimulatedLeg(p1.params)
    rig = FaultyRig(leg)
    sup = Supervisor(SupervisorConfig(angle_min_deg=60.0), dt=0.01)
    rec = run_session(rig, est, ConstantStimulation(0.6), ref, 300, p1.stimulation, supervisor=sup)
    theta = np.rad2deg(rec.series.theta)
    assert theta.min() < 60.0  # the leg crossed the guard (activation and momentum carry it on)...
    off = np.array(rig.sent)[theta < 60.0]
    assert len(off) > 0 and np.all(off == 0.0)  # ...with the stimulation off on every such sample
    assert any(e.kind == "angle_guard" for e in rec.events)
    assert any(e.kind == "angle_guard_cleared" for e in rec.events)  # and falls back into the range


def test_absolute_deadlines_do_not_drift_and_overrun_policy(p1):
    clock = FakeClock(100.0)
    timer = LoopTimer(0.01, clock)
    timer.start()
    for k in range(1000):
        assert timer.wait(k) == 0.0
        clock.advance(0.003)  # work
        nxt, _ = timer.finish(k, clock.now() - 0.003)
        assert nxt == k + 1
    assert clock.now() == pytest.approx(100.0 + 999 * 0.01 + 0.003, abs=1e-9)
    # an overrunning controller: skipped samples under "skip", a stop after K in a row
    model, ref, est = _setup(p1)
    clock = FakeClock()
    rig = FaultyRig(SimulatedLeg(p1.params))
    rec = run_session(
        rig,
        est,
        Slow(clock, at=20, extra_s=0.025),
        ref,
        200,
        p1.stimulation,
        options=SessionOptions(realtime=True, clock=clock, overrun=OverrunPolicy("skip", 3)),
    )
    assert not rec.completed and "deadlines missed in a row" in rec.stop_reason
    assert rec.timing["overruns"] == 3 and rec.timing["skipped_samples"] >= 6
    assert rig.stimulating is False  # stop_stimulation() on the way out
    ks = np.round(rec.series.t / 0.01).astype(int)
    assert ks[20:].tolist() == [20, 23, 26]  # the slots whose deadlines passed were skipped


def test_overrun_policy_hold_runs_every_sample_late(p1):
    """Under "hold" no sample slot is dropped: the next sample starts at once, late, and the loop catches up."""
    model, ref, est = _setup(p1)
    clock = FakeClock()
    rig = FaultyRig(SimulatedLeg(p1.params))
    ctrl = Slow(clock, at=20, extra_s=0.015)
    ctrl.until = 22  # three slow samples (20, 21, 22), 15 ms each: two overruns in a row, then recovery
    rec = run_session(
        rig,
        est,
        ctrl,
        ref,
        100,
        p1.stimulation,
        options=SessionOptions(realtime=True, clock=clock, overrun=OverrunPolicy("hold", 5)),
    )
    assert rec.completed
    ks = np.round(rec.series.t / 0.01).astype(int)
    assert ks.tolist() == list(range(100))  # every sample ran, none skipped
    assert rec.timing["skipped_samples"] == 0 and rec.timing["overruns"] >= 2
    late = rec.series.lateness
    assert late[21] > 0.004 and late[22] > 0.009  # started late: the previous samples ran over
    assert np.all(late[30:] == 0.0)  # caught up on the absolute schedule afterwards
    assert [e.kind for e in rec.events].count("deadline_missed") >= 2


def test_a_fallback_that_also_fails_stops_the_session(p1):
    model, ref, est = _setup(p1)
    rig = FaultyRig(SimulatedLeg(p1.params))
    rec = run_session(rig, est, Raising(at=50), ref, 200, p1.stimulation, fallback=Raising(at=60))
    assert not rec.completed and "controller failure" in rec.stop_reason
    sent = np.array(rig.sent)
    assert sent[50] == 0.0 and np.all(sent[50:61] <= sent[49])  # off at the first failure...
    # ...and stopped at the second: nothing written for sample 60, stimulation stopped on the way out
    assert len(sent) == 60 and rig.stimulating is False
    failures = [e for e in rec.events if e.kind == "controller_failure"]
    assert [e.k for e in failures] == [50, 60]
    assert "switching to the fallback" in failures[0].detail and "session stopped" in failures[1].detail


def test_nmpc_with_preview_acts_before_a_reference_change(p1):
    """With preview the NMPC sees a step of the reference coming within its horizon (0.5 s) and moves
    before it; holding the current reference (the chapter's setting) it cannot."""
    model = KneeModel(p1.params)
    ref = ReferenceTrajectory(model, ReferenceSchedule.from_degrees([(0, 40), (8.0, 20)]), 0.01, 900, 50)
    runs = {}
    for preview in (False, True):
        rig = FaultyRig(SimulatedLeg(p1.params))
        ctrl = NMPC.for_participant(p1, model=model, iterations=5, preview=preview)
        runs[preview] = run_session(
            rig, StateEstimator(p1.params.Ta, 0.01, 0.02), ctrl, ref, 900, p1.stimulation
        ).series
    held, seen = runs[False], runs[True]
    before = (seen.t >= 7.6) & (seen.t < 8.0)
    assert np.array_equal(held.u[:700], seen.u[:700])  # more than a horizon before the change: the same
    # 20 deg is more extension: the previewing controller raises the stimulation ahead of the change
    assert np.mean(seen.u[before] - held.u[before]) > 0.01
    assert np.max(np.abs(np.rad2deg(held.theta[before]) - 40.0)) < 0.2  # the holding one stays put
    assert np.mean(np.rad2deg(seen.theta[before] - held.theta[before])) < -0.1  # the other starts to move
    # and reaches the new reference with less error in the second after the change
    after = (seen.t >= 8.0) & (seen.t < 9.0)
    e = {k: np.sqrt(np.mean(np.rad2deg(v.theta[after] - v.theta_ref[after]) ** 2)) for k, v in runs.items()}
    assert e[True] < e[False]


def test_stop_file(p1, tmp_path):
    model, ref, est = _setup(p1)
    stop = tmp_path / "STOP"
    rig = FaultyRig(SimulatedLeg(p1.params))

    def on_sample(k, row):
        if k == 30:
            stop.write_text("")

    with pytest.raises(EmergencyStop, match="stop file"):
        run_session(
            rig,
            est,
            ConstantStimulation(0.3),
            ref,
            200,
            p1.stimulation,
            options=SessionOptions(stop_file=stop),
            on_sample=on_sample,
        )
    assert len(rig.sent) == 31 and rig.stimulating is False


def test_log_streams_every_sample_and_converts(p1, tmp_path):
    model, ref, est = _setup(p1, n=400, start=1.0)
    path = tmp_path / "s.log"
    log = SessionLog(
        path, {"participant": "P1", "protocol": "regulation", "windows": {"transient": [[1, 2]], "steady": [[2, 4]]}}
    )
    rig = FaultyRig(SimulatedLeg(p1.params), {200: "nan"})
    ctrl = NMPC.for_participant(p1, model=model, iterations=2)
    rec = run_session(rig, est, ctrl, ref, 400, p1.stimulation, log=log)
    back = read_log(path)
    assert back.complete and len(back.series) == 400
    assert np.array_equal(back.series.u, rec.series.u)
    kinds = [e["kind"] for e in back.events]
    # the NMPC's first command rises faster than the slew limit: reported (once) in the log too
    assert kinds[0] == "slew_limit" and [k for k in kinds if k != "slew_limit"] == ["sensor_invalid"]
    res = log_to_result(path, tmp_path / "result")
    assert (tmp_path / "result" / "timeseries.csv").exists()
    assert res.metrics.ssrms_deg[0] == pytest.approx(
        np.sqrt(
            np.nanmean(
                np.rad2deg(rec.series.theta - rec.series.theta_ref)[(rec.series.t >= 2) & (rec.series.t < 4)] ** 2
            )
        )
    )
    assert np.isfinite(res.metrics.ssrms_deg[0])  # the faulty sample is left out
    with pytest.raises(FileExistsError):
        SessionLog(path, {})


SCRIPT = r"""
import sys, time, math
from fesmpc.model import load_participant, KneeModel
from fesmpc.control.nmpc import NMPC
from fesmpc.control.reference import ReferenceSchedule, ReferenceTrajectory
from fesmpc.estimation import StateEstimator
from fesmpc.plant import SimulatedLeg
from fesmpc.runtime.rig import SimulatedRig
from fesmpc.runtime.log import SessionLog
from fesmpc.runtime.loop import run_session, SessionOptions

class ReportingRig(SimulatedRig):
    def write(self, u, current_mA):
        super().write(u, current_mA)
        print("u", u, flush=True)
    def stop_stimulation(self):
        super().stop_stimulation()
        print("stopped", flush=True)

p1 = load_participant("P1"); model = KneeModel(p1.params)
ref = ReferenceTrajectory(model, ReferenceSchedule.from_degrees([(0, 40)]), 0.01, 6000, 50)
ctrl = NMPC.for_participant(p1, model=model, iterations=2)
ctrl.set_reference(ref); ctrl.step([1.5, 0.0, 0.0], 0)  # compile before announcing
log = SessionLog(sys.argv[1], {"participant": "P1"})
print("ready", flush=True)
run_session(ReportingRig(SimulatedLeg(p1.params)), StateEstimator(p1.params.Ta, 0.01), ctrl, ref, 6000,
            p1.stimulation, log=log, options=SessionOptions(realtime=True))
"""


def _start(tmp_path):
    script = tmp_path / "session.py"
    script.write_text(SCRIPT)
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path / "s.log")], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    lines = [proc.stdout.readline() for _ in range(50)]  # half a second of real-time control
    assert all(l.startswith("u ") for l in lines)
    return proc


def test_sigterm_stops_stimulation_and_closes_the_log(tmp_path):
    proc = _start(tmp_path)
    try:
        proc.send_signal(signal.SIGTERM)
        rest, _ = proc.communicate(timeout=10)
    finally:
        proc.kill()
    assert rest.strip().splitlines()[-1] == "stopped"
    log = read_log(tmp_path / "s.log")
    assert log.complete and "SIGTERM" in log.summary["stop_reason"]
    assert log.events[-1]["kind"] == "emergency_stop"
    assert len(log.series) >= 45  # the samples before the signal (it may land between write and record)


def test_sigkill_leaves_a_readable_log_up_to_the_last_flush(tmp_path):
    proc = _start(tmp_path)
    try:
        time.sleep(0.3)
        proc.kill()
        proc.wait(timeout=10)
    finally:
        proc.kill()
    log = read_log(tmp_path / "s.log")
    assert not log.complete
    # flushed at least every 100 ms: at most ~10 samples of the ~0.8 s run are missing
    assert len(log.series) >= 60
    assert np.all(np.diff(log.series.t) > 0)


class StreamingRig(SimulatedRig):
    """A rig that is the clock master: sample k is stamped k dt by the rig and arrives ``transit(k)`` later on
    the controller's (fake) clock, as a network rig's datagrams do."""

    def __init__(self, leg, clock, transit, glitch=None):
        super().__init__(leg)
        self.clock, self.transit, self.k, self.glitch = clock, transit, 0, glitch or {}

    def read(self):
        arrival = 50.0 + self.k * 0.01 + self.transit(self.k)
        if self.clock.now() < arrival:
            self.clock.sleep_until(arrival)
        r = replace(self.leg.read(), t=self.glitch.get(self.k, self.k * 0.01), seq=self.k + 1)
        self.k += 1
        return r


def test_rig_paced_lateness_is_measured_from_the_quickest_arrival(p1):
    # the first sample arrives 3 ms after its stamp, the usual one 0.2 ms, sample 60 2.2 ms: lateness is 2 ms
    # at sample 60 and 0 elsewhere (not -2.8 ms, as it would be measured from a first sample that came late)
    model, ref, est = _setup(p1, n=120)
    clock = FakeClock(40.0)
    transit = lambda k: 3e-3 if k == 0 else (2.2e-3 if k == 60 else 2e-4)  # noqa: E731
    slow = Slow(clock, at=90, extra_s=0.0)
    slow.step = lambda x, k: (clock.advance(0.012) if k == 90 else None) or 0.3
    # stamps that cannot be right (0.5 s in the future, NaN) must not move the baseline
    rig = StreamingRig(SimulatedLeg(p1.params), clock, transit, glitch={75: 0.75 + 0.5, 80: math.nan})
    rec = run_session(
        rig,
        est,
        slow,
        ref,
        120,
        p1.stimulation,
        options=SessionOptions(sync_to_rig=True, clock=clock, handle_signals=False),
    )
    late = rec.series.lateness
    normal = np.r_[1:60, 61:75, 76:80, 81:91]
    assert late[0] == 0.0 and np.all(np.abs(late[normal]) < 1e-9)
    # (the baseline creeps up 1e-4 dt = 1 us per sample to follow a clock drift: 1 us less at sample 60)
    assert late[60] == pytest.approx(2e-3 - 1e-6, abs=1e-9)
    assert late[75] == pytest.approx(-0.5, abs=1e-3) and np.isnan(late[80])
    assert late[91] == pytest.approx(2e-3 - 1e-6, abs=1e-9)  # sample 91 was read 2 ms late: sample 90 took 12 ms
    assert rec.timing["overruns"] == 1
    assert [e.k for e in rec.events if e.kind == "deadline_missed"] == [90]


def test_paced_loop_pauses_the_garbage_collector_and_restores_it(p1):
    import gc

    seen = []

    class Probe(Raising):
        def step(self, x, k):
            seen.append(gc.isenabled())
            if k == 30:
                raise RuntimeError("boom")  # the way out through a controller failure restores it too
            return 0.2

    model, ref, est = _setup(p1, n=60)
    assert gc.isenabled()
    rec = run_session(
        FaultyRig(SimulatedLeg(p1.params)),
        est,
        Probe(0),
        ref,
        60,
        p1.stimulation,
        options=SessionOptions(realtime=True, clock=FakeClock(), handle_signals=False),
    )
    assert not rec.completed and seen and not any(seen)
    assert gc.isenabled()
    seen.clear()
    run_session(FaultyRig(SimulatedLeg(p1.params)), est, Probe(99), ref, 20, p1.stimulation)  # not paced
    assert all(seen)


class LateSampleRig(StreamingRig):
    """Sample ``late_k`` comes only after the controller's read for it timed out (a stale reading first)."""

    def __init__(self, *args, late_k, **kw):
        super().__init__(*args, **kw)
        self.late_k, self.last, self.stalled = late_k, None, False

    def read(self):
        if self.k == self.late_k and not self.stalled:
            self.stalled = True
            self.clock.advance(0.015)  # the read timeout
            return replace(self.last, fresh=False)
        self.last = super().read()
        return self.last


def test_a_sample_arriving_after_its_read_timed_out_is_recorded_again_not_a_crash(p1):
    model, ref, est = _setup(p1, n=120)
    clock = FakeClock(40.0)
    rig = LateSampleRig(SimulatedLeg(p1.params), clock, lambda k: 2e-4, late_k=50)
    rec = run_session(
        rig,
        est,
        ConstantStimulation(0.3),
        ref,
        120,
        p1.stimulation,
        options=SessionOptions(sync_to_rig=True, clock=clock, handle_signals=False),
    )
    assert rec.completed, rec.stop_reason
    s = rec.series
    k = np.round(s.t / 0.01).astype(int)
    assert len(s) == 121 and k.tolist() == list(range(51)) + list(range(50, 120))
    assert s.u[50] == 0.0 and np.isnan(s.lateness[50])  # the stale row: no stimulation
    assert [e.kind for e in rec.events if e.k == 50][:1] == ["sensor_stale"]
