"""Benchmark of the hybrid NMPC (stimulation + motor torque in one OCP) beside the one-input NMPC, same process.

For 1, 2 and 5 iterations of each step rule (adaptive, bb, newton): the time per control step (median, p99)
of the hybrid NMPC in closed loop with the exact hybrid leg (15 lb, the fatigue model on, references 40, 30,
60, 40 deg), the one-input NMPC's on the same leg without its motor, their ratio, and the hybrid loop's cost
against the converged loop's (the hybrid NMPC solved to tol 1e-8 every step), as ``fesmpc bench`` reports for
the one-input NMPC. The closed-loop cost is the OCP's stage cost along the loop: the tracking error weighted
by Q, the stimulation's and the motor torque's errors from the step's steady-state target weighted by R and the
motor weight.

Run: python benchmarks/bench_hybrid_nmpc.py [--steps N] [--json]
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import time
from typing import Any

import numpy as np

from fesmpc.control.gpm import GradientProjection
from fesmpc.control.hybrid_nmpc import HybridNMPC
from fesmpc.control.nmpc import NMPC
from fesmpc.control.reference import ReferenceSchedule, ReferenceTrajectory
from fesmpc.defaults import DT_S
from fesmpc.model import KneeModel, load_participant
from fesmpc.plant import make_plant
from fesmpc.plant.hybrid import make_hybrid_plant

LOAD_KG = 15.0 * 0.45359237
RULES = ("adaptive", "bb", "newton")
ITERATIONS = (1, 2, 5)


class TrueFitness:
    """The leg's own fitness as the controllers' fatigue source (a benchmark of the solver, not the observer)."""

    kind = "fatigue"
    motor_held_Nm = 0.0

    def __init__(self, leg: Any) -> None:
        self.leg = leg

    def model_disturbance(self) -> tuple[float, float, float]:
        mu = float(self.leg.x[3])
        return 0.0, mu, mu

    def check_references(self, angles: list[float]) -> None:
        """Every angle is reachable with the motor."""


def _reference(model: KneeModel, steps: int, horizon: int) -> ReferenceTrajectory:
    seg = steps * DT_S / 4
    sched = ReferenceSchedule.from_degrees([(0.0, 40), (seg, 30), (2 * seg, 60), (3 * seg, 40)])
    return ReferenceTrajectory(model, sched, DT_S, steps, horizon)


def _loop(part: Any, hybrid: bool, method: GradientProjection, steps: int) -> dict[str, Any]:
    model = KneeModel(part.params.with_load(LOAD_KG))
    if hybrid:
        leg = make_hybrid_plant(part, "exact", m_load=LOAD_KG, fatigue=True)
        ctrl: Any = HybridNMPC.for_participant(part, TrueFitness(leg), model=model)
        ctrl.solver.set_method(method)
    else:
        leg = make_plant(part, "exact", m_load=LOAD_KG, fatigue=True)
        ctrl = NMPC.for_participant(part, model=model, iterations=method.max_iter, step=method.step)
        ctrl.set_method(method)
    ref = _reference(model, steps, ctrl.horizon)
    ctrl.set_reference(ref)
    ctrl.warmup()
    t_ns = np.zeros(steps)
    cost = 0.0
    Q, R = np.asarray(part.Q), part.R
    W, tmax = (ctrl.ocp.motor_weight, part.motor.tau_max_Nm) if hybrid else (0.0, 1.0)
    gc_was = gc.isenabled()
    gc.disable()
    try:
        for k in range(steps):
            x = leg.x[:3].copy()
            t0 = time.perf_counter_ns()
            u = ctrl.step(x, k)
            t_ns[k] = time.perf_counter_ns() - t0
            leg.write(u)
            e = x - np.array([ref.xdes[k, 0], 0.0, ctrl.target[0] if hybrid else ref.xdes[k, 2]])
            if hybrid:
                du = (u[0] - ctrl.target[0], (u[1] - ctrl.target[1]) / tmax)
                cost += DT_S * float(e @ Q @ e + R * du[0] ** 2 + W * du[1] ** 2)
            else:
                cost += DT_S * float(e @ Q @ e + R * (u - ref.udes[k]) ** 2)
    finally:
        if gc_was:
            gc.enable()
    return {"t_ns": t_ns, "cost": cost}


def _stats(t_ns: np.ndarray) -> dict[str, float]:
    return {"median_us": float(np.median(t_ns) / 1e3), "p99_us": float(np.percentile(t_ns, 99) / 1e3)}


def run(participant: str = "P1", steps: int = 1200) -> dict[str, Any]:
    """Every setting's figures (see the module docstring)."""
    part = load_participant(participant)
    converged = _loop(part, True, GradientProjection(max_iter=5000, tol=1e-8, step="newton"), steps)
    rows = []
    for rule in RULES:
        for it in ITERATIONS:
            m = GradientProjection(max_iter=it, step=rule)
            h, o = _loop(part, True, m, steps), _loop(part, False, m, steps)
            hs, os_ = _stats(h["t_ns"]), _stats(o["t_ns"])
            rows.append(
                {
                    "step": rule,
                    "iterations": it,
                    "hybrid": hs,
                    "one_input": os_,
                    "median_ratio": hs["median_us"] / os_["median_us"],
                    "hybrid_cost_rel": h["cost"] / converged["cost"] - 1.0,
                }
            )
    return {
        "participant": participant,
        "steps": steps,
        "converged": {**_stats(converged["t_ns"]), "cost": converged["cost"]},
        "rows": rows,
    }


def format_table(res: dict[str, Any]) -> str:
    """The figures as a text table."""
    c = res["converged"]
    lines = [
        f"hybrid NMPC vs one-input NMPC, {res['participant']}, {res['steps']} steps of 10 ms, the same process",
        f"converged hybrid loop (newton to tol 1e-8): median {c['median_us']:.0f} us, p99 {c['p99_us']:.0f} us, "
        f"cost {c['cost']:.5g}",
        f"{'rule':9s} {'it':>3s} {'hybrid med':>11s} {'p99':>8s} {'1-input med':>12s} {'p99':>8s} "
        f"{'ratio':>6s} {'cost vs converged':>18s}",
    ]
    for r in res["rows"]:
        h, o = r["hybrid"], r["one_input"]
        lines.append(
            f"{r['step']:9s} {r['iterations']:3d} {h['median_us']:9.1f}us {h['p99_us']:6.1f}us "
            f"{o['median_us']:10.1f}us {o['p99_us']:6.1f}us {r['median_ratio']:6.2f} "
            f"{100 * r['hybrid_cost_rel']:+17.3f}%"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--participant", default="P1")
    ap.add_argument("--steps", type=int, default=1200)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    out = run(args.participant, args.steps)
    print(json.dumps(out, indent=2) if args.json else format_table(out))
    assert math.isfinite(out["converged"]["cost"])
