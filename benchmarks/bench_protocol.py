"""Wall time of simulating the 35 s `steps` protocol with the NMPC at 5 iterations (target: under 1 s).

Run: python benchmarks/bench_protocol.py [--repeats 5]
Prints the median and worst wall time over the repeats, the NMPC's time per step, and, as a peer in the
same process, the same protocol with the PID (the loop's and plant's own cost without the solver).
"""

import argparse
import statistics
import time

from fesmpc.experiments.run import run_protocol


def _time(controller: str, repeats: int) -> tuple[list[float], dict]:
    run_protocol("steps", "P1", controller=controller, iterations=5)  # load compiled kernels
    walls, res = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = run_protocol("steps", "P1", controller=controller, iterations=5)
        walls.append(time.perf_counter() - t0)
    return walls, res.metrics.step_time_us


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    nmpc, st = _time("nmpc", args.repeats)
    pid, _ = _time("pid", args.repeats)
    print("steps protocol (35 s, 3500 samples, P1, exact plant at 1 kHz)")
    print(
        f"  NMPC, 5 adaptive iterations: median {statistics.median(nmpc):.3f} s, worst {max(nmpc):.3f} s "
        f"(target < 1 s); NMPC step median {st['median']:.0f} us, p99 {st['p99']:.0f} us"
    )
    print(f"  PID (loop + plant + estimator only): median {statistics.median(pid):.3f} s")
    print(f"  ratio NMPC / PID wall time: {statistics.median(nmpc) / statistics.median(pid):.1f}x")
