"""Real-time benchmark: 60 s at 100 Hz with the NMPC against `fesmpc rig-sim` on localhost.

Targets: no missed deadline, p99 lateness under 1 ms, stimulation command latency (read to write) p99 under
0.5 ms. The peers in the same run: the same session with the controller sleeping until each sample arrives
(no spinning), and the same 60 s paced in real time against the in-process simulated leg.

Run: python benchmarks/bench_realtime.py [--seconds 60]
"""

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from fesmpc.experiments.run import RunConfig, run


def _protocol(folder: Path, seconds: float) -> str:
    path = folder / "long_regulation.toml"
    path.write_text(
        f'name = "regulation_{seconds:g}s"\nduration_s = {seconds}\nreference = [[5.0, 40.0]]\n'
        f"[windows]\ntransient = [[5.0, 10.0]]\nsteady = [[10.0, {seconds}]]\n"
    )
    return str(path)


def _figures(res) -> dict:
    s = res.series
    lat = s.lateness[np.isfinite(s.lateness)] * 1e3
    rw = s.latency[np.isfinite(s.latency)] * 1e3
    return {
        "samples": len(s),
        "missed_deadlines": int(res.metadata["timing"]["overruns"]),
        "lateness_median_ms": float(np.median(lat)),
        "lateness_p99_ms": float(np.percentile(lat, 99)),
        "read_to_write_median_ms": float(np.median(rw)),
        "read_to_write_p99_ms": float(np.percentile(rw, 99)),
        "nmpc_step_median_us": res.metrics.step_time_us["median"],
        "nmpc_step_p99_us": res.metrics.step_time_us["p99"],
        "ssrms_deg": res.metrics.ssrms_deg[0],
    }


def _against_rig_sim(proto: str, spin_ms: float):
    """One session against a fresh `fesmpc rig-sim` process; the result and the rig's own statistics."""
    sim = subprocess.Popen(
        [sys.executable, "-m", "fesmpc.runtime.rigsim", "--listen", "127.0.0.1:0", "--quiet"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        port = int(sim.stdout.readline().rsplit(":", 1)[1])
        res = run(RunConfig(protocol=proto, participant="P1", rig=f"udp://127.0.0.1:{port}", rig_spin_ms=spin_ms))
    finally:
        sim.terminate()
        out, _ = sim.communicate(timeout=10)
    return res, json.loads(out.strip().splitlines()[-1].split(" ", 2)[2])


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        proto = _protocol(Path(tmp), args.seconds)
        udp, rig_stats = _against_rig_sim(proto, spin_ms=0.8)
        udp_sleep, rig_stats_sleep = _against_rig_sim(proto, spin_ms=0.0)
        local = run(RunConfig(protocol=proto, participant="P1", realtime=True))
    res = {
        "udp_rig_sim": _figures(udp),
        "udp_rig_sim_no_spin": _figures(udp_sleep),
        "in_process_realtime": _figures(local),
        "rig_side": {
            "tick_lateness_us": rig_stats["tick_lateness_us"],
            "sensor_to_command_us": rig_stats["command_latency_us"],
            "commands_late": rig_stats["commands_late"],
            "watchdog_trips": rig_stats["watchdog_trips"],
            "ticks_skipped": rig_stats["skipped"],
            "ticks_skipped_no_spin": rig_stats_sleep["skipped"],
        },
    }
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        cols = ("udp_rig_sim", "udp_rig_sim_no_spin", "in_process_realtime")
        print(f"{args.seconds:g} s at 100 Hz, NMPC (5 adaptive iterations), P1")
        print(f"{'':28}{'UDP rig-sim':>14}{'UDP, no spin':>14}{'in-process':>14}")
        for key in (
            "samples",
            "missed_deadlines",
            "lateness_median_ms",
            "lateness_p99_ms",
            "read_to_write_median_ms",
            "read_to_write_p99_ms",
            "nmpc_step_median_us",
            "nmpc_step_p99_us",
        ):
            print(f"{key:28}" + "".join(f"{res[c][key]:>14.3f}" for c in cols))
        r = res["rig_side"]
        print(
            f"rig side: tick lateness median {r['tick_lateness_us']['median']:.0f} us, p99 "
            f"{r['tick_lateness_us']['p99']:.0f} us; SENSOR sent -> COMMAND received median "
            f"{r['sensor_to_command_us']['median']:.0f} us, p99 {r['sensor_to_command_us']['p99']:.0f} us; "
            f"late commands {r['commands_late']}; ticks the rig-sim itself skipped (no SENSOR sent): "
            f"{r['ticks_skipped']} (no-spin run: {r['ticks_skipped_no_spin']})"
        )
        print("targets: 0 missed deadlines, lateness p99 < 1 ms, read-to-write p99 < 0.5 ms")
