"""The benchmark compares like with like: its gradient projection and IPOPT solve the same OCP each step."""

import casadi  # noqa: F401 - a test dependency (the IPOPT peer): missing, it is a failure, not a skip
import pytest

from fesmpc.bench import BenchConfig, format_table, run_benchmark


def test_converged_closed_loops_agree_through_reference_changes():
    # 120 steps: the reference changes every 30 steps, inside the 50-step horizon. If the two controllers saw
    # different references over their horizon (one previewing the change, one holding the current value), the
    # closed-loop costs would differ by tens of percent.
    res = run_benchmark(BenchConfig(steps=120, repeats=1))
    # (the closed-loop cost is not monotone in the per-step accuracy: a few iterations may come out a little
    # below the converged loop, so only the size of the difference is checked)
    for rule in ("adaptive", "bb", "newton"):
        for it in ("5", "10"):
            assert abs(res[rule][it]["cost_rel"]) < 1e-2, (rule, it)
    # the second-order rule at one iteration is as good as IPOPT's converged loop, to 1e-4
    assert abs(res["newton"]["1"]["cost_rel"]) < 1e-4
    assert set(res["speedup_vs_ipopt"]) == {"2", "5"}
    # time to accuracy picks, per solver, the cheapest setting within each level
    tta = res["time_to_accuracy"]
    assert list(tta) == ["+0.5%", "+0.1%", "+0.01%", "+0.001%"]
    for level, row in zip((5e-3, 1e-3, 1e-4, 1e-5), tta.values()):
        for solver, best in row.items():
            if best is None or solver == "ipopt":
                continue
            runs = res["acados"] if solver == "acados" else res[solver.split(" ")[1]]
            within = [r["median_us"] for r in runs.values() if r.get("cost_rel", 1.0) <= level]
            assert best["median_us"] == min(within) and best["cost_rel"] <= level


def test_table_names_the_participant_benchmarked():
    # a tiny run (8 steps, N = 10, no IPOPT): only the labels matter here
    res = run_benchmark(BenchConfig(participant="P2", steps=8, horizon=10, ipopt=False, repeats=1))
    assert res["problem"]["participant"] == "P2"
    head = format_table(res).splitlines()[0]
    assert head.startswith("P2 nonlinear, N = 10, 8 closed-loop steps")
    assert "P1" not in format_table(res)
