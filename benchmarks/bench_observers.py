"""Step-time benchmark of the offset-free and fatigue-aware NMPC beside the chapter's NMPC, in one run.

Each controller runs the same closed loop (the ``steps`` protocol, 40/20/60 deg, on the virtual participant,
seed 0) at 5 gradient iterations per step. What is timed per sample is what the session loop does between
reading the sensors and writing the stimulation: the estimator's update (the chapter's differentiator, or the
EKF) plus the controller's step (for the observers: their estimates put into the model and the target
recomputed). Prints median and p99 per controller [us], their ratio to the chapter's NMPC measured in the
same process, and the share of the 10 ms period. Run:
    python benchmarks/bench_observers.py [--participant P1] [--iterations 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from fesmpc.control.nmpc import NMPC
from fesmpc.control.reference import ReferenceSchedule, ReferenceTrajectory
from fesmpc.defaults import DT_S, HORIZON
from fesmpc.estimation import DisturbanceEKF, StateEstimator
from fesmpc.experiments.protocols import load_protocol
from fesmpc.model import KneeModel, load_participant
from fesmpc.plant import make_plant


def _loop(part, model, ref, n, observer: str, iterations: int, seed: int) -> np.ndarray:
    """Per-sample time of estimator update + controller step [s] over one closed-loop run."""
    est = DisturbanceEKF.for_participant(part, model, DT_S, observer) if observer != "none" else None
    ctrl = NMPC.for_participant(part, model=model, iterations=iterations, observer=est)
    estimator = est or StateEstimator(model.params.Ta, DT_S, 0.02)
    ctrl.set_reference(ref)
    ctrl.warmup()
    if est is not None:
        est.warmup()
    ctrl.reset()
    estimator.reset()
    leg = make_plant(part, "virtual", dt=DT_S, seed=seed)
    leg.warmup()
    times = np.empty(n)
    u = 0.0
    clock = time.perf_counter
    for k in range(n):
        r = leg.read()
        t0 = clock()
        x = estimator.update(r.angle_rad, u, r.torque_Nm)
        u = ctrl.step(x, k)
        times[k] = clock() - t0
        leg.write(u)
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--participant", default="P1")
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    part = load_participant(args.participant)
    proto = load_protocol("steps")
    model = KneeModel(part.params)
    n = int(round(proto.duration_s / DT_S))
    ref = ReferenceTrajectory(model, ReferenceSchedule.from_degrees(proto.schedule_degrees()), DT_S, n, HORIZON)
    out = {}
    for obs in ("none", "offset", "fatigue", "none"):  # the chapter's twice: first and last, for drift
        t = _loop(part, model, ref, n, obs, args.iterations, args.seed)
        active = t[ref.active[:n]]  # samples where the controller solves (regulation on)
        key = obs if obs not in out else "none (again)"
        out[key] = {
            "median_us": float(np.median(active) * 1e6),
            "p99_us": float(np.percentile(active, 99) * 1e6),
            "max_us": float(active.max() * 1e6),
            "n": int(active.size),
        }
    base = out["none"]["median_us"]
    for v in out.values():
        v["ratio_median_to_chapter"] = v["median_us"] / base
        v["share_of_period_p99"] = v["p99_us"] * 1e-6 / DT_S
    if args.json:
        print(json.dumps(out, indent=1))
        return
    print(
        f"{args.participant}, steps protocol, virtual participant seed {args.seed}, {args.iterations} iterations; "
        "estimator update + controller step per sample"
    )
    names = {
        "none": "chapter NMPC",
        "offset": "offset-free NMPC",
        "fatigue": "fatigue-aware NMPC",
        "none (again)": "chapter NMPC (again)",
    }
    for key, v in out.items():
        print(
            f"  {names[key]:22s} median {v['median_us']:7.1f} us  p99 {v['p99_us']:7.1f} us  "
            f"x{v['ratio_median_to_chapter']:.2f} of the chapter's median  "
            f"p99 = {100 * v['share_of_period_p99']:.2f} % of the {DT_S * 1e3:g} ms period"
        )


if __name__ == "__main__":
    main()
