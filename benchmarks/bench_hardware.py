"""Hardware benchmark: sessions at 100 Hz through an emulated stimulator and encoder on ptys (`fesmpc device-sim`
in its own process), beside the same session against the UDP rig (`fesmpc rig-sim`), each idle and with both
cores kept busy by two other processes, with and without `--realtime-priority`.

Figures per run: the loop's missed deadlines, stale samples and the device's (or rig's) watchdog trips over the
session, and, for the device, the time from the controller's decision to the command's last byte written on the
pty (median, p99). Targets under load with real-time priority: 0 missed deadlines, 0 stale samples, no watchdog
trip.

Run: python benchmarks/bench_hardware.py [--seconds 60] [--stimulator rehastim2|p24] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from fesmpc.runtime.log import read_log

PY = sys.executable


def _protocol(folder: Path, seconds: float) -> str:
    path = folder / "long_regulation.toml"
    path.write_text(
        f'name = "regulation_{seconds:g}s"\nduration_s = {seconds}\nreference = [[2.0, 40.0]]\n'
        f"[windows]\ntransient = [[2.0, 4.0]]\nsteady = [[{min(8.0, seconds / 2)}, {seconds}]]\n"
    )
    return str(path)


def _busy(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([PY, "-c", "while True: pass"]) for _ in range(n)]


def _session(proto: str, rig: str, folder: Path, priority: bool) -> dict:
    log = folder / f"s{time.monotonic_ns()}.jsonl"
    out = folder / f"o{time.monotonic_ns()}"
    cmd = [
        PY,
        "-m",
        "fesmpc.cli",
        "run",
        proto,
        "--participant",
        "P1",
        "--rig",
        rig,
        "--log",
        str(log),
        "--out",
        str(out),
        "--json",
    ] + (["--realtime-priority"] if priority else [])
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode not in (0, 3):
        raise RuntimeError(f"session failed ({r.returncode}): {r.stderr[-2000:]}")
    meta = json.loads((out / "metadata.json").read_text())
    kinds = [e["kind"] for e in read_log(log).events]
    res = {
        "missed_deadlines": int(meta["timing"]["overruns"]),
        "stale_samples": kinds.count("sensor_stale"),
        "stop_reason": meta["stop_reason"],
        "priority_granted": bool(meta.get("realtime_priority"))
        and all(g["sched_fifo_priority"] is not None for g in meta["realtime_priority"]),
    }
    if "rig_io" in meta:
        io = meta["rig_io"]
        res |= {
            "decision_to_written_median_us": io["decision_to_written"]["median_us"],
            "decision_to_written_p99_us": io["decision_to_written"]["p99_us"],
            "io_max_gap_s": io["max_gap_s"],
        }
    return res


def _device_run(proto: str, folder: Path, stimulator: str, priority: bool) -> dict:
    rig = folder / "rig.toml"
    # the emulated devices always run at real-time priority: they stand in for stimulators and encoders with
    # processors of their own, which the processes competing for this machine's cores do not slow down
    sim = subprocess.Popen(
        [
            PY,
            "-m",
            "fesmpc.cli",
            "device-sim",
            "--stimulator",
            stimulator,
            "--rig-file",
            str(rig),
            "--realtime-priority",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        while True:
            line = sim.stdout.readline()
            if not line:
                raise RuntimeError(f"device-sim exited before it was ready (exit code {sim.wait()})")
            if "device-sim ready" in line:
                break
        res = _session(proto, str(rig), folder, priority)
    finally:
        sim.terminate()
        out, _ = sim.communicate(timeout=10)
    stats = json.loads(out.strip().splitlines()[-1].split("stats ", 1)[1])
    # a trip after the session ended (the port closed) stops nothing: count those that stopped stimulation
    return res | {
        "watchdog_trips": stats["watchdog_stops"],
        "device_max_gap_s": stats["max_gap_s"],
        "bad_frames": stats["bad_frames"],
    }


def _udp_run(proto: str, folder: Path, priority: bool) -> dict:
    sim = subprocess.Popen(
        [PY, "-m", "fesmpc.runtime.rigsim", "--listen", "127.0.0.1:0", "--quiet"]
        + (["--realtime-priority"] if priority else []),
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        port = int(sim.stdout.readline().rsplit(":", 1)[1])
        res = _session(proto, f"udp://127.0.0.1:{port}", folder, priority)
    finally:
        sim.terminate()
        out, _ = sim.communicate(timeout=10)
    stats = json.loads(out.strip().splitlines()[-1].split(" ", 2)[2])
    return res | {"watchdog_trips": stats["watchdog_trips"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--stimulator", choices=("rehastim2", "p24"), default="rehastim2")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        proto = _protocol(folder, args.seconds)
        for load in ("idle", "busy"):
            hogs = _busy(os.cpu_count() or 2) if load == "busy" else []
            try:
                for priority in (False, True):
                    tag = f"{load}, {'realtime priority' if priority else 'normal priority'}"
                    results[f"device ({args.stimulator}), {tag}"] = _device_run(
                        proto, folder, args.stimulator, priority
                    )
                    results[f"UDP rig-sim, {tag}"] = _udp_run(proto, folder, priority)
            finally:
                for h in hogs:
                    h.kill()
                    h.wait()
    if args.json:
        print(json.dumps(results, indent=2))
        return
    print(
        f"{args.seconds:g} s at 100 Hz, NMPC (5 adaptive iterations), P1; busy = {os.cpu_count()} processes "
        "spinning beside the session"
    )
    keys = (
        "missed_deadlines",
        "stale_samples",
        "watchdog_trips",
        "decision_to_written_median_us",
        "decision_to_written_p99_us",
        "priority_granted",
    )
    print(f"{'run':52}" + "".join(f"{k.replace('decision_to_written', 'dec->pty'):>18}" for k in keys))
    for name, r in results.items():
        cells = []
        for k in keys:
            v = r.get(k)
            cells.append(f"{'-' if v is None else (f'{v:.0f}' if isinstance(v, float) else str(v)):>18}")
        print(f"{name:52}" + "".join(cells))
    print("targets (busy, realtime priority): 0 missed deadlines, 0 stale samples, 0 watchdog trips")


if __name__ == "__main__":
    main()
