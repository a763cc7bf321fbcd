"""Identification benchmark: the time of `fesmpc identify`'s fit on the full battery (six tests, 5 on P1's
exact leg with a 4000-count encoder and 0.2 N m load-cell noise, plus the fatigue test), its number of model
simulations and simulated samples, beside two peers run in the same process:

- the same fit with a plain finite-difference Jacobian (every test re-simulated for every parameter, as
  scipy's '2-point' does) instead of re-simulating only the tests a parameter acts on;
- one simulation of the whole battery (the unit of the fit's cost).

Prints median and spread over --repeats runs and the ratios. Run:
    python benchmarks/bench_identify.py [--repeats 3] [--participant P1] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from fesmpc.experiments.run import RunConfig
from fesmpc.identification import FitOptions, SegmentInputs, identify, load_battery
from fesmpc.identification.battery import collect
from fesmpc.identification.predict import predict_unit, units_of
from fesmpc.model import load_participant


def _battery(folder: Path, participant: str):
    collect(RunConfig(participant=participant, plant="exact", encoder_counts=4000, torque_noise_Nm=0.2), folder)
    return load_battery(folder)


def _one_simulation_s(battery, values: dict, repeats: int = 20) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for td in battery.tests.values():
            for unit in units_of(td):
                predict_unit(values, td, unit, delay_s=0.0, substeps=5)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--participant", default="P1")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    p = load_participant(args.participant).params
    seg = SegmentInputs(p.m, p.l, p.J)
    with tempfile.TemporaryDirectory() as tmp:
        battery = _battery(Path(tmp) / "battery", args.participant)
        identify(battery, FitOptions(segment=seg))  # compile and warm the kernels
        rows = {}
        for label, sparse in (("sparse", True), ("dense", False)):
            runs = []
            for _ in range(args.repeats):
                r = identify(battery, FitOptions(segment=seg, sparse_jacobian=sparse))
                runs.append(r)
            times = [r.elapsed_s for r in runs]
            rows[label] = {
                "median_s": statistics.median(times),
                "min_s": min(times),
                "max_s": max(times),
                "simulations": runs[-1].simulations,
                "samples": runs[-1].samples_simulated,
                "Fmax": runs[-1].estimates["Fmax"].value,
            }
        one = _one_simulation_s(battery, runs[-1].values)
    out = {
        "participant": args.participant,
        "battery_samples": sum(td.n_samples for td in battery.tests.values()),
        "fit": rows["sparse"],
        "dense_jacobian_peer": rows["dense"],
        "one_battery_simulation_s": one,
        "ratio_dense_over_sparse": rows["dense"]["median_s"] / rows["sparse"]["median_s"],
        "fit_in_battery_simulations": rows["sparse"]["median_s"] / one,
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return
    f, d = rows["sparse"], rows["dense"]
    print(f"battery: {out['battery_samples']} samples (6 tests, {args.participant}, exact leg with sensor noise)")
    print(
        f"fesmpc identify fit: median {f['median_s']:.2f} s (min {f['min_s']:.2f}, max {f['max_s']:.2f}) over "
        f"{args.repeats} runs; {f['simulations']} model simulations of a test unit, {f['samples'] / 1e6:.2f} M samples"
    )
    print(
        f"peer, dense finite-difference Jacobian: median {d['median_s']:.2f} s; {d['simulations']} simulations; "
        f"ratio dense/sparse {out['ratio_dense_over_sparse']:.2f}x "
        f"(same estimate: Fmax {f['Fmax']:.3f} vs {d['Fmax']:.3f} N)"
    )
    print(
        f"one simulation of the whole battery: {1e3 * one:.1f} ms median; the fit costs "
        f"{out['fit_in_battery_simulations']:.0f} of them"
    )


if __name__ == "__main__":
    main()
