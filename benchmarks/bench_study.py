"""Study benchmark: trials per second of the 35 s `steps` protocol with the NMPC at 5 iterations, in one
process, on 2 local worker processes and on a 2-worker Dask cluster (a scheduler and two one-thread workers
started here on 127.0.0.1), all in one run; the scaling efficiency of each against the single process; the
per-trial overhead of the parallel paths (scheduling, serialisation, storing) as a fraction of the trial time;
and the memory of a long study (peak resident size of the driver and of the workers, sampled as it runs).

Targets: at least 1.8x on 2 local workers, at least 1.6x through Dask; memory flat over the long study.

Run: python benchmarks/bench_study.py [--trials 24] [--memory-trials 2000] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from fesmpc.studies import ResultStore, run_study, study_from_dict


def _study(n: int, protocol: str, root: Path, name: str):
    return study_from_dict(
        {
            "name": name,
            "protocols": [protocol],
            "plant": "virtual",
            "model": "nominal",
            "seeds": [0],
            "population": {
                "name": name,
                "base": "P1",
                "size": n,
                "seed": 11,
                "parameters": {
                    "Fmax": {"dist": "normal", "mean": 1161.4, "sd": 80.0, "low": 950.0, "high": 1400.0},
                    "Ta": {"dist": "lognormal", "median": 0.16, "sigma": 0.15},
                },
            },
            "controller": [{"kind": "nmpc", "iterations": 5}],
        },
        name,
        root,
    )


def _rss_kb(pid: int) -> tuple[int, int]:
    """(VmRSS, VmHWM) of a process [kB] (Linux)."""
    vals = {}
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith(("VmRSS:", "VmHWM:")):
                k, v = line.split(":")
                vals[k] = int(v.split()[0])
    return vals.get("VmRSS", 0), vals.get("VmHWM", 0)


def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout.split()
    return [int(p) for p in out]


def _cluster(folder: Path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    sched = folder / "scheduler.json"
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "distributed.cli.dask_scheduler",
                "--host",
                "127.0.0.1",
                "--port",
                "0",
                "--no-dashboard",
                "--scheduler-file",
                str(sched),
            ],
            env=env,
            cwd=folder,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    ]
    while not sched.exists():
        time.sleep(0.1)
    address = json.loads(sched.read_text())["address"]
    procs.append(
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "distributed.cli.dask_worker",
                address,
                "--nthreads",
                "1",
                "--nworkers",
                "2",
                "--no-dashboard",
                "--host",
                "127.0.0.1",
            ],
            env=env,
            cwd=folder,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    )
    from distributed import Client

    with Client(address, timeout=30) as c:
        c.wait_for_workers(2, timeout=120)
        c.run(lambda: __import__("fesmpc.experiments.run"))  # workers import fesmpc (by reference) before timing
    return address, procs


def _timed(st, out: Path, **kw) -> dict:
    t0 = time.perf_counter()
    run = run_study(st, out, **kw)
    wall = time.perf_counter() - t0
    rows = ResultStore(out).rows()
    busy = sum(r["elapsed_s"] for r in rows)
    return {
        "mode": run.mode,
        "trials": run.ran,
        "wall_s": wall,
        "trials_per_s": run.ran / wall,
        "trial_s_median": sorted(r["elapsed_s"] for r in rows)[len(rows) // 2],
        "busy_s": busy,
        "failed": run.failed,
    }


def _memory(st, out: Path, address: str, procs: list) -> dict:
    samples: list[tuple[float, int, list[int]]] = []
    stop = threading.Event()
    workers = [p for p in _children(procs[1].pid)] or [procs[1].pid]

    def watch() -> None:
        while not stop.is_set():
            drv = _rss_kb(os.getpid())[0]
            wk = []
            for w in workers:
                try:
                    wk.append(_rss_kb(w)[0])
                except OSError:
                    pass
            samples.append((time.monotonic(), drv, wk))
            time.sleep(1.0)

    t = threading.Thread(target=watch, daemon=True)
    t.start()
    run = run_study(st, out, scheduler=address)
    stop.set()
    t.join()
    n = len(samples)
    first, last = samples[max(0, n // 10)], samples[-1]
    return {
        "trials": run.ran,
        "failed": run.failed,
        "driver_rss_MB_at_10pct": first[1] / 1024,
        "driver_rss_MB_at_end": last[1] / 1024,
        "driver_peak_MB": max(s[1] for s in samples) / 1024,
        "worker_rss_MB_at_10pct": [w / 1024 for w in first[2]],
        "worker_rss_MB_at_end": [w / 1024 for w in last[2]],
        "worker_peak_MB": max((max(s[2]) for s in samples if s[2]), default=0) / 1024,
        "driver_maxrss_MB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=24, help="trials of the steps protocol per mode")
    ap.add_argument("--memory-trials", type=int, default=2000, help="trials of the long study (0: skip)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        st = _study(args.trials, "steps", root, "bench")
        run_study(_study(2, "steps", root, "warm"), root / "warm", workers=1)  # compile / load the kernels
        res = {"single": _timed(st, root / "single", workers=1), "local2": _timed(st, root / "local", workers=2)}
        address, procs = _cluster(root)
        try:
            res["dask2"] = _timed(st, root / "dask", scheduler=address)
            if args.memory_trials:
                (root / "short.toml").write_text(
                    'name = "short"\nduration_s = 3.0\nreference = [[0.5, 40.0]]\n[windows]\nsteady = [[1.5, 3.0]]\n'
                )
                res["memory"] = _memory(
                    _study(args.memory_trials, "short.toml", root, "long"), root / "long", address, procs
                )
        finally:
            for p in reversed(procs):
                p.terminate()
                p.wait(20)
    one = res["single"]["trials_per_s"]
    for k in ("local2", "dask2"):
        r = res[k]
        r["speedup"] = r["trials_per_s"] / one
        # overhead per trial: the workers' time not spent inside trials, over the time in trials
        r["overhead_fraction"] = (2 * r["wall_s"] - r["busy_s"]) / r["busy_s"]
    if args.json:
        print(json.dumps(res, indent=2))
        return
    print(f"steps protocol (35 s), NMPC 5 iterations, {args.trials} trials per mode, virtual P1-like participants")
    print(f"single process:  {one:.2f} trials/s (median trial {res['single']['trial_s_median']:.2f} s)")
    for k, name in (("local2", "2 local workers"), ("dask2", "2-worker Dask cluster")):
        r = res[k]
        print(
            f"{name}: {r['trials_per_s']:.2f} trials/s, speedup {r['speedup']:.2f}x "
            f"(efficiency {50 * r['speedup']:.0f} %), overhead {100 * r['overhead_fraction']:.1f} % of the trial time"
        )
    if "memory" in res:
        m = res["memory"]
        print(
            f"memory over a {m['trials']}-trial study on the Dask cluster: "
            f"driver {m['driver_rss_MB_at_10pct']:.0f} MB at "
            f"10 % -> {m['driver_rss_MB_at_end']:.0f} MB at the end (peak {m['driver_peak_MB']:.0f} MB); workers "
            f"{', '.join(f'{v:.0f}' for v in m['worker_rss_MB_at_10pct'])} MB -> "
            f"{', '.join(f'{v:.0f}' for v in m['worker_rss_MB_at_end'])} MB (peak {m['worker_peak_MB']:.0f} MB)"
        )


if __name__ == "__main__":
    main()
