"""The live monitor (``fesmpc run --monitor``, ``fesmpc monitor --replay``): its server process, its page in a
real browser (Debian's chromium driven by Playwright) and real-time sessions against the simulated leg."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
import zipfile
from pathlib import Path

import pytest

from browser import chromium
from fesmpc import cli
from fesmpc.control.pid import PID
from fesmpc.control.reference import ReferenceSchedule, ReferenceTrajectory
from fesmpc.estimation import StateEstimator
from fesmpc.model import KneeModel, load_participant
from fesmpc.plant import SimulatedLeg
from fesmpc.runtime.clock import FakeClock
from fesmpc.runtime.log import SessionLog, read_log
from fesmpc.runtime.loop import EmergencyStop, SessionOptions, run_session
from fesmpc.runtime.monitor import SERVER_GONE, STOP_REASON, MonitorConfig, MonitorServer, parse_address
from fesmpc.runtime.replay import replay_log
from fesmpc.runtime.rig import SimulatedRig

P1 = load_participant("P1")
STATUS = "window.fesmpcMonitor && window.fesmpcMonitor.status === {!r}"


@pytest.fixture(scope="module")
def browser():
    """One headless chromium for the module's tests."""
    with chromium() as b:
        yield b


@pytest.fixture
def page(browser):
    pg = browser.new_page(viewport={"width": 1400, "height": 820})
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    yield pg
    pg.close()
    assert not errors, errors  # the page's script never threw


class RecordingRig(SimulatedRig):
    """The simulated leg, remembering every command and when stimulation was set to zero."""

    def __init__(self, leg):
        super().__init__(leg)
        self.writes: list[tuple[float, float]] = []
        self.stopped_at: float | None = None

    def write(self, u, current_mA):
        super().write(u, current_mA)
        self.writes.append((time.time(), u))

    def stop_stimulation(self):
        super().stop_stimulation()
        if self.stopped_at is None:
            self.stopped_at = time.time()


class Session:
    """A real-time session (PID, 100 Hz, the simulated leg) on its own thread, fed to a started monitor."""

    def __init__(self, monitor: MonitorServer, log_path: Path, seconds: float = 20.0) -> None:
        model = KneeModel(P1.params)
        n = int(seconds * 100)
        self.ref = ReferenceTrajectory(model, ReferenceSchedule.from_degrees([(0.0, 40.0)]), 0.01, n, 50)
        self.rig = RecordingRig(SimulatedLeg(P1.params))
        self.feed = monitor.begin({"participant": "P1", "protocol": "test", "controller": "pid"})
        self.log_path = log_path
        self.error: BaseException | None = None
        self.record = None
        self.thread = threading.Thread(target=self._run, args=(n,), daemon=True)
        self.thread.start()

    def _run(self, n: int) -> None:
        log = SessionLog(self.log_path, {"participant": "P1", "protocol": "test"})
        try:
            self.record = run_session(
                self.rig,
                StateEstimator(P1.params.Ta, 0.01, 0.02),
                PID.for_participant(P1),
                self.ref,
                n,
                P1.stimulation,
                log=log,
                taps=[self.feed],
                options=SessionOptions(realtime=True, stop_sources=(self.feed,)),
            )
        except BaseException as err:  # noqa: BLE001 - the test looks at it
            self.error = err

    def close(self) -> None:
        self.feed.request_stop("the test is over")
        self.thread.join(5)


def _wait(pg, status: str, timeout_s: float = 5.0) -> float:
    """Seconds until the page's status is ``status`` (polled from here: Playwright's own polling evaluates
    strings in the page, which the page's Content-Security-Policy forbids, as it should)."""
    t0 = time.monotonic()
    while not pg.evaluate(STATUS.format(status)):
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(
                f"the page did not show {status} within {timeout_s} s: "
                f"{pg.evaluate('window.fesmpcMonitor && window.fesmpcMonitor.status')}"
            )
        time.sleep(0.01)
    return time.monotonic() - t0


def _ws(monitor: MonitorServer, query: str = "", **kw):
    from websockets.sync.client import connect

    return connect(f"ws://127.0.0.1:{monitor.port}/ws{query}", open_timeout=5, **kw)


def _get(url: str, headers: dict | None = None) -> int:
    try:
        with urllib.request.urlopen(urllib.request.Request(url, headers=headers or {}), timeout=5) as r:
            return r.status
    except urllib.error.HTTPError as err:
        return err.code


# ------------------------------------------------------------------------------------------- the loop's side
class _Source:
    """A stop source that asks to stop when told, with an incident to log first."""

    def __init__(self):
        self.reason = None
        self.pending = []

    def stop_requested(self):
        return self.reason

    def drain_events(self):
        out, self.pending = self.pending, []
        return out


class _RequestWhileWaiting(FakeClock):
    """A stop request that arrives while the loop waits for a deadline at or after ``at`` [s]."""

    def __init__(self, source):
        super().__init__()
        self.source, self.at = source, None

    def sleep_until(self, t):
        if self.at is not None and t >= self.at:
            self.source.reason = "stopped while waiting"
        super().sleep_until(t)


def _counting(ctrl, seen, at, action):
    """``ctrl`` recording the samples it computes, calling ``action()`` during sample ``at``."""
    step = ctrl.step

    def counting(x, k):
        seen.append(k)
        if k == at:
            action()
        return step(x, k)

    ctrl.step = counting
    return ctrl


def test_a_stop_source_stops_the_session_before_the_next_command(tmp_path):
    model = KneeModel(P1.params)
    ref = ReferenceTrajectory(model, ReferenceSchedule.from_degrees([(0.0, 40.0)]), 0.01, 100, 50)
    src, seen = _Source(), []

    def press():  # the request arrives while sample 10 is being computed
        src.pending.append(("test_stop", "pressed"))
        src.reason = "stopped from the test"

    rig = RecordingRig(SimulatedLeg(P1.params))
    with pytest.raises(EmergencyStop, match="stopped from the test"):
        run_session(
            rig,
            StateEstimator(P1.params.Ta, 0.01),
            _counting(PID.for_participant(P1), seen, 10, press),
            ref,
            100,
            P1.stimulation,
            log=SessionLog(tmp_path / "a.jsonl", {}),
            options=SessionOptions(realtime=True, clock=FakeClock(), stop_sources=(src,), handle_signals=False),
        )
    assert seen[-1] == 10  # no command after the request
    assert rig.stopped_at is not None and not rig.stimulating
    kinds = [(e["kind"], e["detail"]) for e in read_log(tmp_path / "a.jsonl").events]
    assert kinds[-2:] == [("test_stop", "pressed"), ("emergency_stop", "stopped from the test")]
    # a request that comes while the loop waits for sample 21's deadline: sample 21 gets no command either
    src2, seen2 = _Source(), []
    clock = _RequestWhileWaiting(src2)
    ctrl = _counting(PID.for_participant(P1), seen2, 20, lambda: setattr(clock, "at", clock.now() + 1e-4))
    with pytest.raises(EmergencyStop, match="stopped while waiting"):
        run_session(
            RecordingRig(SimulatedLeg(P1.params)),
            StateEstimator(P1.params.Ta, 0.01),
            ctrl,
            ref,
            100,
            P1.stimulation,
            options=SessionOptions(realtime=True, clock=clock, stop_sources=(src2,), handle_signals=False),
        )
    assert seen2[-1] == 20


def test_the_feed_drops_samples_rather_than_wait_for_a_stalled_server():
    """The loop's side of the monitor never waits: with the server's process frozen, the pipe fills and
    samples are dropped (counted, reported once a second), each hand-over still a few microseconds."""
    with MonitorServer(MonitorConfig(port=0)) as mon:
        feed = mon.begin({})
        os.kill(mon.pid, signal.SIGSTOP)
        try:
            row = {f: 0.5 for f in feed._fields}
            longest = 0.0
            for k in range(5000):  # more than the pipe holds (~1700 samples)
                t0 = time.perf_counter()
                feed.sample(k, row)
                longest = max(longest, time.perf_counter() - t0)
            # one hand-over takes microseconds; 50 ms is above a loaded machine's preemption of the loop's thread
            # and below a wait for the frozen server worth having (several control periods)
            assert feed.dropped_samples > 1000 and longest < 0.05, longest
            behind = [d for kind, d in feed.drain_events() if kind == "monitor_behind"]
            assert behind and behind[0].startswith(f"{feed.dropped_samples} sample(s) not handed to the monitor")
            assert feed.drain_events() == ()  # once a second at most
        finally:
            os.kill(mon.pid, signal.SIGCONT)


def test_a_stop_pressed_before_the_session_begins_keeps_it_from_stimulating():
    model = KneeModel(P1.params)
    ref = ReferenceTrajectory(model, ReferenceSchedule.from_degrees([(0.0, 40.0)]), 0.01, 50, 50)
    with MonitorServer(MonitorConfig(port=0)) as mon:
        with _ws(mon) as ws:
            ws.send(json.dumps({"type": "stop"}))
            while json.loads(ws.recv(timeout=2))["type"] != "stop_ack":
                pass
        feed = mon.begin({})
        assert feed.stop_requested() == STOP_REASON
        rig = RecordingRig(SimulatedLeg(P1.params))
        with pytest.raises(EmergencyStop, match=STOP_REASON):
            run_session(
                rig,
                StateEstimator(P1.params.Ta, 0.01),
                PID.for_participant(P1),
                ref,
                50,
                P1.stimulation,
                taps=[feed],
                options=SessionOptions(stop_sources=(feed,), handle_signals=False),
            )
        assert rig.writes == [] and rig.stopped_at is not None


def test_addresses_and_limits_are_checked():
    assert parse_address("8765") == ("127.0.0.1", 8765)
    assert parse_address("0.0.0.0:0") == ("0.0.0.0", 0)
    assert parse_address("[::1]:9000") == ("::1", 9000)
    for bad in ("", "x", "host:", ":80", "1.2.3.4:70000", "::1:80", "a b:80", "[::1]80"):
        with pytest.raises(ValueError, match=r"\[HOST:\]PORT"):
            parse_address(bad)
    assert MonitorConfig().loopback and MonitorConfig(host="localhost").loopback
    assert not MonitorConfig(host="0.0.0.0").loopback and not MonitorConfig(host="lab-pc.local").loopback
    with pytest.raises(ValueError, match="update_hz"):
        MonitorConfig(update_hz=0)
    assert MonitorServer(MonitorConfig(host="0.0.0.0")).token and MonitorServer().token is None


def test_bad_monitor_options_on_the_command_line_are_bad_input(tmp_path, capsys):
    assert cli.main(["monitor", "--replay", str(tmp_path / "none.jsonl")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "x.jsonl").write_text("")
    assert cli.main(["monitor", "--replay", str(tmp_path / "x.jsonl"), "--speed", "0"]) == 2
    assert "replay speed" in capsys.readouterr().err
    assert cli.main(["run", "regulation", "--monitor", "host:port"]) == 2
    assert "[HOST:]PORT" in capsys.readouterr().err
    assert cli.main(["run", "regulation", "--monitor", "0", "--monitor-linger", "-1"]) == 2
    assert cli.main(["run", "id-pendulum", "--monitor", "0"]) == 2
    assert "identification tests" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------- the page
def test_live_page_stop_button_and_bad_messages(page, tmp_path):
    """>= 20 updates/s reach the page; bad messages are dropped and logged while the session goes on; STOP
    ends it with stimulation zero and the reason in the log; the page then offers the result folder."""
    with MonitorServer(MonitorConfig(port=0)) as mon:
        s = Session(mon, tmp_path / "live.jsonl")
        try:
            page.goto(mon.local_url)
            _wait(page, "LIVE")
            n0 = page.evaluate("[window.fesmpcMonitor.updates, window.fesmpcMonitor.samples]")
            time.sleep(2.0)
            n1 = page.evaluate("[window.fesmpcMonitor.updates, window.fesmpcMonitor.samples]")
            updates_per_s, samples_per_s = (n1[0] - n0[0]) / 2.0, (n1[1] - n0[1]) / 2.0
            print(f"\nupdates/s reaching the page: {updates_per_s:.1f}, samples/s: {samples_per_s:.0f}")
            assert updates_per_s >= 20 and samples_per_s >= 90
            angle = page.locator("#values tr", has_text="angle [deg]").locator("td.num").inner_text()
            assert 10.0 < float(angle) < 100.0

            # a misbehaving client: each of these is dropped and logged, and the session goes on
            with _ws(mon) as ws:
                for bad in (
                    "not json",
                    b"\x00\x01binary",
                    json.dumps({"type": "reference", "angle_deg": 10}),
                    json.dumps({"type": "current", "mA": 80}),
                    json.dumps({"type": "stop", "x": 1}),
                    "x" * 10_000,
                ):
                    ws.send(bad)
                for _ in range(30):  # faster than 5 messages/s
                    ws.send("{}")
                assert json.loads(ws.recv(timeout=2))["type"] in ("hello", "history", "update")
                ws.send("y" * 100_000)  # larger than a frame may be: the connection is closed (1009)
                with pytest.raises(Exception) as closed:
                    while True:
                        ws.recv(timeout=2)
                assert (
                    getattr(getattr(closed.value, "rcvd", None), "code", None) == 1009
                    or getattr(getattr(closed.value, "sent", None), "code", None) == 1009
                )
            time.sleep(0.2)
            assert s.thread.is_alive() and s.error is None
            u0 = page.evaluate("window.fesmpcMonitor.updates")
            time.sleep(1.0)  # (and the incidents held back by the once-a-second limit are counted)
            assert page.evaluate("window.fesmpcMonitor.updates") > u0 and page.evaluate(STATUS.format("LIVE"))
            assert s.rig.writes[-1][1] > 0  # the leg is being stimulated

            page.click("#stop")
            s.thread.join(2.0)
            assert not s.thread.is_alive()
            clicked_ms = page.evaluate("window.fesmpcMonitor.stopClickedAt")
            latency_ms = s.rig.stopped_at * 1e3 - clicked_ms
            print(f"click to stimulation zero: {latency_ms:.1f} ms")
            assert latency_ms < 500  # the benchmark measures it (median of 20 runs)
            assert isinstance(s.error, EmergencyStop) and str(s.error) == STOP_REASON
            assert not s.rig.stimulating and all(t <= s.rig.stopped_at for t, _ in s.rig.writes)
            _wait(page, "ENDED", 2)  # the session's loop is over (its reason and folder follow)

            log = read_log(tmp_path / "live.jsonl")
            assert log.summary["stop_reason"] == "emergency stop: stopped from the monitor"
            events = [(e["kind"], e["detail"]) for e in log.events]
            assert events[-1] == ("emergency_stop", STOP_REASON)
            stops = [i for i, (k, d) in enumerate(events) if k == "monitor_stop"]
            assert len(stops) == 1 and "STOP pressed on the page" in events[stops[0]][1]
            assert len(events) - stops[0] <= 3  # logged with the stop (perhaps beside a missed deadline)
            dropped = " | ".join(d for k, d in events if k == "monitor_message_dropped")
            # one line per cause and second; the others of the same cause are counted, with the last one
            for what in (
                "not JSON",
                "binary message",
                '\'{"type": "reference"',
                "message of 10000 bytes",
                "more than 5 messages/s",
                "larger than 65536 bytes",
                "more in the last second, the last: message '{}'",
            ):
                assert what in dropped, (what, dropped)

            # after the session: why it ended, and its folder to download
            folder = tmp_path / "result"
            folder.mkdir()
            (folder / "summary.json").write_text("{}")
            mon.end("emergency stop: stopped from the monitor", folder, [tmp_path / "live.jsonl"])
            page.locator("#download-box").wait_for(state="visible", timeout=2000)
            assert page.evaluate(STATUS.format("ENDED"))
            assert "Session ended: emergency stop: stopped from the monitor" in page.inner_text("#banner")
            assert page.is_disabled("#stop")
            with page.expect_download() as dl:
                page.click("#download")
            names = zipfile.ZipFile(dl.value.path()).namelist()
            assert sorted(n.split("/", 1)[1] for n in names) == ["live.jsonl", "summary.json"]
        finally:
            s.close()


def test_a_killed_or_frozen_server_shows_disconnected_within_a_second(page, tmp_path):
    mon = MonitorServer(MonitorConfig(port=0)).start()
    s = Session(mon, tmp_path / "killed.jsonl")
    try:
        page.goto(mon.local_url)
        _wait(page, "LIVE")
        os.kill(mon.pid, signal.SIGSTOP)  # frozen: the socket stays open, nothing comes
        frozen_s = _wait(page, "DISCONNECTED", 1.0)
        assert page.locator("#values tr", has_text="angle [deg]").locator("td.num").inner_text() == "–"
        os.kill(mon.pid, signal.SIGCONT)
        _wait(page, "LIVE", 5)  # the page reconnects by itself
        os.kill(mon.pid, signal.SIGKILL)
        killed_s = _wait(page, "DISCONNECTED", 1.0)
        print(f"\nDISCONNECTED after: frozen server {frozen_s:.3f} s, killed server {killed_s:.3f} s")
        assert "not live" in page.inner_text("#banner")
        # the session stops too: its STOP button is gone
        s.thread.join(2.0)
        assert isinstance(s.error, EmergencyStop) and str(s.error) == SERVER_GONE
        assert not s.rig.stimulating
        log = read_log(tmp_path / "killed.jsonl")
        assert log.summary["stop_reason"] == f"emergency stop: {SERVER_GONE}"
        assert any(e["kind"] == "monitor_error" and SERVER_GONE in e["detail"] for e in log.events)
    finally:
        s.close()
        mon.shutdown()


def test_off_the_loopback_every_connection_needs_the_token(page):
    # listening on every address; the test itself connects through the loopback only
    with MonitorServer(MonitorConfig(host="0.0.0.0", port=0)) as mon:
        base, token = f"http://127.0.0.1:{mon.port}", mon.token
        assert token and len(token) >= 32 and mon.local_url == f"{base}/?token={token}"
        assert _get(f"{base}/") == 403
        assert _get(f"{base}/?token=wrong") == 403
        assert _get(f"{base}/monitor.js") == 403
        assert _get(f"{base}/?token={token}") == 200
        assert _get(f"{base}/monitor.js?token={token}") == 200
        from websockets.exceptions import InvalidStatus

        for query in ("", "?token=", f"?token={token[:-1]}"):
            with pytest.raises(InvalidStatus, match="403"):
                _ws(mon, query)
        with _ws(mon, f"?token={token}") as ws:
            assert json.loads(ws.recv(timeout=2))["type"] == "hello"
        with pytest.raises(InvalidStatus, match="403"):  # another site's page, even with the token
            _ws(mon, f"?token={token}", origin="http://evil.example")
        page.goto(mon.local_url)  # the page loads its files and its websocket with the token
        _wait(page, "WAITING")
        incidents = mon.begin({}).drain_events()
        refused = [d for k, d in incidents if k == "monitor_refused"]
        assert any("without a valid token" in d for d in refused) and any("origin" in d for d in refused)
    with MonitorServer(MonitorConfig(port=0)) as mon:  # the loopback: no token, but only loopback names
        assert mon.token is None
        assert _get(f"http://127.0.0.1:{mon.port}/") == 200
        assert _get(f"http://127.0.0.1:{mon.port}/", {"Host": f"attacker.example:{mon.port}"}) == 403
        assert _get(f"http://127.0.0.1:{mon.port}/../../etc/passwd") == 404
        assert _get(f"http://127.0.0.1:{mon.port}/result.zip") == 404


def _fast_log(path: Path, n: int = 300) -> None:
    model = KneeModel(P1.params)
    ref = ReferenceTrajectory(model, ReferenceSchedule.from_degrees([(0.0, 40.0)]), 0.01, n, 50)
    run_session(
        SimulatedRig(SimulatedLeg(P1.params)),
        StateEstimator(P1.params.Ta, 0.01, 0.02),
        PID.for_participant(P1),
        ref,
        n,
        P1.stimulation,
        log=SessionLog(path, {"participant": "P1", "protocol": "replayed"}),
    )


def test_replay_plays_a_log_on_the_same_page(page, tmp_path):
    _fast_log(tmp_path / "s.jsonl")
    with MonitorServer(MonitorConfig(port=0)) as mon:
        page.goto(mon.local_url)
        _wait(page, "WAITING")
        assert mon.wait_for_page(1)
        t0 = time.monotonic()
        log = replay_log(tmp_path / "s.jsonl", mon, speed=10)
        took = time.monotonic() - t0
        assert took >= 2.99 / 10 * 0.95  # 3 s of samples at 10x
        with _ws(mon) as ws:  # a replay has nothing to stop
            ws.send(json.dumps({"type": "stop"}))
            while (m := json.loads(ws.recv(timeout=2)))["type"] != "stop_ack":
                pass
            assert m["accepted"] is False
        mon.end("replay ended")
        _wait(page, "REPLAY ENDED", 2)
        assert page.evaluate("window.fesmpcMonitor.samples") == len(log.series) == 300
        assert page.evaluate("window.fesmpcMonitor.events") == len(log.events) > 0
        assert page.is_disabled("#stop")


def test_fesmpc_run_with_monitor_offers_the_result_folder_and_lingers(page, tmp_path):
    proto = tmp_path / "short.toml"
    proto.write_text(
        'name = "short"\nduration_s = 2.0\nreference = [[0.0, 40.0]]\n'
        "[windows]\ntransient = [[0.0, 1.0]]\nsteady = [[1.0, 2.0]]\n"
    )
    env = dict(os.environ, PYTHONPATH=str(Path(cli.__file__).resolve().parents[1]))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "fesmpc.cli",
            "run",
            str(proto),
            "--controller",
            "pid",
            "--realtime",
            "--monitor",
            "127.0.0.1:0",
            "--monitor-linger",
            "60",
            "--json",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        line = proc.stderr.readline()
        assert "live monitor at http://127.0.0.1:" in line, line
        page.goto(line.split(" at ", 1)[1].split()[0])
        _wait(page, "ENDED", 30)
        assert page.locator("#plot-motor").is_hidden()  # no knee motor on this machine: no motor panel
        page.locator("#download-box").wait_for(state="visible", timeout=10_000)  # after the folder was written
        assert "Session ended: completed" in page.inner_text("#banner")
        with page.expect_download() as dl:
            page.click("#download")
        names = {n.split("/", 1)[1] for n in zipfile.ZipFile(dl.value.path()).namelist()}
        assert {"timeseries.csv", "metadata.json", "summary.json", "figure.png", "session.jsonl"} <= names
        meta = json.loads(
            zipfile.ZipFile(dl.value.path()).read(
                next(n for n in zipfile.ZipFile(dl.value.path()).namelist() if n.endswith("metadata.json"))
            )
        )
        assert meta["monitor"]["token_required"] is False and meta["monitor"]["port"] > 0
        assert "offered on the monitor's page for 60 s" in proc.stderr.readline()
        proc.send_signal(signal.SIGINT)  # Ctrl-C closes the monitor; the exit code is the session's
        out, _ = proc.communicate(timeout=10)
        assert proc.returncode == 0 and "ssrms_deg" in json.loads(out)
        _wait(page, "DISCONNECTED", 2)
    finally:
        proc.kill()


def _values(page) -> dict[str, str]:
    """The page's table of current values, label -> text."""
    return dict(
        page.evaluate(
            "Array.from(document.querySelectorAll('#values tr'))"
            ".map(r => [r.cells[0].textContent, r.cells[1].textContent])"
        )
    )


def test_a_session_with_the_knee_motor_plots_its_torque_and_names_the_active_actuator(page, tmp_path):
    proto = tmp_path / "short-hybrid.toml"
    proto.write_text(
        'name = "short-hybrid"\nduration_s = 6.0\nreference = [[1.0, 40.0]]\nload_lb = 15.0\nfatigue = true\n'
        "motor = true\n[windows]\ntransient = [[1.0, 3.0]]\nsteady = [[3.0, 6.0]]\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "fesmpc.cli", "run", str(proto), "--controller", "hybrid-nmpc", "--realtime",
         "--monitor", "127.0.0.1:0", "--monitor-linger", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        line = proc.stderr.readline()
        assert "live monitor at http://127.0.0.1:" in line, line
        page.goto(line.split(" at ", 1)[1].split()[0])
        page.locator("#plot-motor canvas").first.wait_for(state="visible", timeout=20_000)
        # the hybrid NMPC shares the load: both actuators act, the motor with several N m once its slew allows
        page.wait_for_function(
            "() => { const v = Object.fromEntries(Array.from(document.querySelectorAll('#values tr'))"
            ".map(r => [r.cells[0].textContent, r.cells[1].textContent]));"
            " return v['active actuator'] === 'stimulation + motor' && +v['motor torque applied [N m]'] > 5; }",
            timeout=20_000,
        )
        values = _values(page)
        assert "motor_Nm" not in values  # not listed twice, raw
        proc.communicate(timeout=30)
    finally:
        proc.kill()
