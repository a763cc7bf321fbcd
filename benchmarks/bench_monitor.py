"""Live monitor benchmark: STOP latency in a real browser, and the loop's timing with a page that stalls.

(a) Click-to-zero: a real-time session (NMPC, 5 iterations, the simulated leg, 100 Hz) watched in Debian's
    chromium (Playwright); after a random 0.5-1 s, STOP is clicked. Measured: from the click (the page's
    clock) to the rig's zero command (the session's), and from the request reaching the session's process to
    the zero command. Targets: median click-to-zero < 100 ms; request-to-zero within one period (10 ms).
(b) A stalled page: 60 s at 100 Hz (NMPC, as `fesmpc run --realtime`) with the monitor, a client that
    connects and never reads (reconnecting whenever the server drops it) and a client that reads, both in
    another process; beside the same session without a monitor, in the same process. Target: 0 missed
    deadlines with the stalled client.

Run: python benchmarks/bench_monitor.py [--runs 20] [--seconds 60] [--json]
"""

import argparse
import json
import random
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from fesmpc.control.nmpc import NMPC
from fesmpc.control.reference import ReferenceSchedule, ReferenceTrajectory
from fesmpc.estimation import StateEstimator
from fesmpc.experiments.run import RunConfig, run
from fesmpc.model import KneeModel, load_participant
from fesmpc.plant import SimulatedLeg
from fesmpc.runtime.loop import EmergencyStop, SessionOptions, run_session
from fesmpc.runtime.monitor import MonitorConfig, MonitorServer
from fesmpc.runtime.rig import SimulatedRig

CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


class _Rig(SimulatedRig):
    def __init__(self, leg):
        super().__init__(leg)
        self.stopped_at = None

    def stop_stimulation(self):
        super().stop_stimulation()
        if self.stopped_at is None:
            self.stopped_at = time.time()


def _status(page, status, timeout_s=10.0):
    t0 = time.monotonic()
    while not page.evaluate(f"window.fesmpcMonitor && window.fesmpcMonitor.status === {status!r}"):
        if time.monotonic() - t0 > timeout_s:
            raise RuntimeError(f"the page did not show {status}")
        time.sleep(0.005)


def stop_latency(runs: int) -> dict:
    """(a): ``runs`` sessions, each stopped by a click on the page's STOP button."""
    from playwright.sync_api import sync_playwright

    p1 = load_participant("P1")
    model = KneeModel(p1.params)
    ref = ReferenceTrajectory(model, ReferenceSchedule.from_degrees([(0.0, 40.0)]), 0.01, 3000, 50)
    ctrl = NMPC.for_participant(p1, model=model, iterations=5)
    click_ms, request_ms = [], []
    with MonitorServer(MonitorConfig(port=0)) as mon, sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=shutil.which("chromium") or "/usr/bin/chromium", args=CHROMIUM_ARGS
        )
        page = browser.new_page(viewport={"width": 1400, "height": 820})
        page.goto(mon.local_url)
        _status(page, "WAITING")
        for _ in range(runs):
            rig = _Rig(SimulatedLeg(p1.params))
            feed = mon.begin({"participant": "P1", "protocol": "bench", "controller": "nmpc"})
            reached = []
            request = feed.request_stop
            feed.request_stop = lambda reason, _r=request, _seen=reached: (_seen.append(time.time()), _r(reason))
            out = {}

            def session(rig=rig, feed=feed, out=out):
                try:
                    run_session(
                        rig,
                        StateEstimator(p1.params.Ta, 0.01, 0.02),
                        ctrl,
                        ref,
                        3000,
                        p1.stimulation,
                        taps=[feed],
                        options=SessionOptions(realtime=True, stop_sources=(feed,)),
                    )
                except EmergencyStop as err:
                    out["stop"] = str(err)

            th = threading.Thread(target=session)
            th.start()
            _status(page, "LIVE")
            time.sleep(random.uniform(0.5, 1.0))
            page.click("#stop")
            th.join(5)
            assert out.get("stop") == "stopped from the monitor", out
            clicked = page.evaluate("window.fesmpcMonitor.stopClickedAt") / 1e3
            click_ms.append((rig.stopped_at - clicked) * 1e3)
            request_ms.append((rig.stopped_at - reached[0]) * 1e3)
        browser.close()

    def stats(v):
        return {"median_ms": float(np.median(v)), "p99_ms": float(np.percentile(v, 99)), "max_ms": float(np.max(v))}

    return {"runs": runs, "click_to_zero": stats(click_ms), "request_to_zero": stats(request_ms)}


CLIENTS = r"""
import base64, json, os, socket, sys, threading, time
port, seconds = int(sys.argv[1]), float(sys.argv[2])
end = time.monotonic() + seconds
out = {"stalled_connections": 0, "updates": 0, "samples": 0}

def stalled():
    while time.monotonic() < end:
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        s.connect(("127.0.0.1", port))
        key = base64.b64encode(os.urandom(16)).decode()
        s.sendall(("GET /ws HTTP/1.1\r\nHost: 127.0.0.1:%d\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                   "Sec-WebSocket-Key: %s\r\nSec-WebSocket-Version: 13\r\n\r\n" % (port, key)).encode())
        out["stalled_connections"] += 1
        while time.monotonic() < end:  # never reads; a masked ping now and then tells whether it is still open
            time.sleep(1.0)
            try:
                s.send(b"\x89\x80" + os.urandom(4))
            except OSError:
                break
        s.close()

def reader():
    from websockets.sync.client import connect
    with connect("ws://127.0.0.1:%d/ws" % port, max_size=None) as ws:
        while time.monotonic() < end:
            try:
                m = json.loads(ws.recv(timeout=1))
            except TimeoutError:
                continue
            if m.get("type") == "update" and m["rows"]:
                out["updates"] += 1
                out["samples"] += len(m["rows"])

ts = [threading.Thread(target=stalled, daemon=True), threading.Thread(target=reader, daemon=True)]
for t in ts: t.start()
for t in ts: t.join(seconds + 5)
out["seconds"] = seconds
print(json.dumps(out), flush=True)
"""


def _figures(res) -> dict:
    s = res.series
    lat = s.lateness[np.isfinite(s.lateness)] * 1e3
    rw = s.latency[np.isfinite(s.latency)] * 1e3
    return {
        "samples": len(s),
        "missed_deadlines": int(res.metadata["timing"]["overruns"]),
        "lateness_median_ms": float(np.median(lat)),
        "lateness_p99_ms": float(np.percentile(lat, 99)),
        "lateness_max_ms": float(np.max(lat)),
        "read_to_write_p99_ms": float(np.percentile(rw, 99)),
    }


def stalled_page(seconds: float, priority: bool) -> dict:
    """(b): the same session with the monitor and a stalled page, and without a monitor (``priority``: the loop
    under SCHED_FIFO, as ``--realtime-priority``)."""
    with tempfile.TemporaryDirectory() as tmp:
        proto = Path(tmp) / "long_regulation.toml"
        proto.write_text(
            f'name = "regulation_{seconds:g}s"\nduration_s = {seconds}\nreference = [[5.0, 40.0]]\n'
            f"[windows]\ntransient = [[5.0, 10.0]]\nsteady = [[10.0, {seconds}]]\n"
        )
        cfg = RunConfig(protocol=str(proto), participant="P1", realtime=True, realtime_priority=priority)
        run(RunConfig(protocol=str(proto), participant="P1"))  # compiled code loaded before either is timed
        with MonitorServer(MonitorConfig(port=0)) as mon:
            clients = subprocess.Popen(
                [sys.executable, "-c", CLIENTS, str(mon.port), str(seconds + 1)], stdout=subprocess.PIPE, text=True
            )
            time.sleep(1.0)  # both clients connected before the session starts
            monitored = run(cfg, monitor=mon)
            client_stats = json.loads(clients.communicate(timeout=seconds + 30)[0])
        plain = run(cfg)
    m, p = _figures(monitored), _figures(plain)
    kinds: dict = {}
    for e in monitored.events:
        if e["kind"].startswith("monitor_"):
            kinds[e["kind"]] = kinds.get(e["kind"], 0) + 1
    behind = sum(int(e["detail"].split()[0]) for e in monitored.events if e["kind"] == "monitor_behind")
    return {
        "with_monitor_and_stalled_page": m,
        "without_monitor": p,
        "ratio_lateness_p99": m["lateness_p99_ms"] / p["lateness_p99_ms"],
        "clients": client_stats,
        "monitor_events": kinds,
        "samples_not_handed_to_the_monitor": behind,
    }


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--skip-stop", action="store_true")
    ap.add_argument("--skip-stall", action="store_true")
    ap.add_argument(
        "--priority",
        choices=("both", "on", "off"),
        default="both",
        help="(b) with the loop under SCHED_FIFO (--realtime-priority), without, or both",
    )
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    res = {}
    if not args.skip_stop:
        res["stop"] = stop_latency(args.runs)
    if not args.skip_stall:
        for prio in {"both": (False, True), "on": (True,), "off": (False,)}[args.priority]:
            res["stall_fifo" if prio else "stall"] = stalled_page(args.seconds, prio)
    if args.json:
        print(json.dumps(res, indent=2))
        raise SystemExit(0)
    if "stop" in res:
        r = res["stop"]
        print(f"(a) STOP clicked in chromium, {r['runs']} real-time sessions (NMPC, 100 Hz):")
        for key, label in (
            ("click_to_zero", "click -> zero command"),
            ("request_to_zero", "request at the session -> zero"),
        ):
            v = r[key]
            print(
                f"    {label:32} median {v['median_ms']:6.1f} ms   p99 {v['p99_ms']:6.1f} ms   "
                f"max {v['max_ms']:6.1f} ms"
            )
        print("    targets: click -> zero median < 100 ms; request -> zero within one period (10 ms)")
    for key, how in (
        ("stall", "default scheduling"),
        ("stall_fifo", "the loop under SCHED_FIFO (--realtime-priority)"),
    ):
        if key not in res:
            continue
        r = res[key]
        m, p = r["with_monitor_and_stalled_page"], r["without_monitor"]
        print(f"(b) {args.seconds:g} s at 100 Hz, NMPC (5 iterations), P1, in-process leg paced in real time, {how}:")
        print(f"    {'':26}{'monitor + stalled page':>24}{'no monitor':>14}")
        for k in (
            "samples",
            "missed_deadlines",
            "lateness_median_ms",
            "lateness_p99_ms",
            "lateness_max_ms",
            "read_to_write_p99_ms",
        ):
            print(f"    {k:26}{m[k]:>24.3f}{p[k]:>14.3f}")
        c = r["clients"]
        print(
            f"    lateness p99 ratio (monitor / none): {r['ratio_lateness_p99']:.3g}; the reading client got "
            f"{c['updates'] / c['seconds']:.1f} updates/s ({c['samples'] / c['seconds']:.0f} samples/s); "
            f"the stalled client connected {c['stalled_connections']} time(s); samples not handed to the "
            f"monitor: {r['samples_not_handed_to_the_monitor']}"
        )
        print(f"    monitor events in the log: {r['monitor_events']}")
        print("    target: 0 missed deadlines with the stalled page")
