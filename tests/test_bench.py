"""The benchmark compares like with like: its gradient projection and IPOPT solve the same OCP each step."""

import casadi  # noqa: F401 - a test dependency (the IPOPT peer): missing, it is a failure, not a skip
import numpy as np
import pytest

from fesmpc.bench import BenchConfig, _fixed_work, fixed_work_iterations, format_table, run_benchmark, step_time_stats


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


def test_solver_spread_takes_each_steps_fastest_repeat():
    """The solver's own spread: per step, its fastest time over the repeats of the same closed loop, so that
    an interruption in one repeat drops out while a step that is slow in every repeat (more iterations) stays."""
    rng = np.random.default_rng(3)
    steps = 200
    base = 10_000.0 + rng.uniform(0.0, 500.0, steps)  # 10 us per step
    base[[40, 90, 120, 180]] = 30_000.0  # four steps (2 %) that are slow every time: the solver's own
    repeats = np.tile(base, (3, 1))
    repeats[0, 5:15] += 50_000.0  # interruptions, each in one repeat only
    repeats[1, 60:70] += 50_000.0
    repeats[2, 150:160] += 50_000.0
    st = step_time_stats(repeats.ravel(), steps)
    assert st["p99_us"] > 55.0  # as measured, the interruptions set the 99th percentile
    assert st["solver_median_us"] == pytest.approx(np.median(base) / 1e3)
    assert st["solver_p99_us"] == pytest.approx(np.percentile(base, 99) / 1e3)  # the slow steps, not 60 us
    assert 29.0 < st["solver_p99_us"] < 31.0
    one = step_time_stats(base, steps)
    assert one["p99_us"] == one["solver_p99_us"]
    with pytest.raises(ValueError, match="whole closed loops of 200 steps, got 299"):
        step_time_stats(repeats.ravel()[:299], steps)


def test_fixed_work_peer_does_its_chain_of_work():
    """The machine's floor is measured with real work: ``n`` dependent multiply-adds, whose result is the
    closed form of the affine recursion (not a loop the compiler dropped)."""
    a, b = 0.9999999, 1e-7  # x <- a x + b
    for n in (1, 1000, 200_000):  # from 3.0 toward the fixed point 1.0 (2e-2 of the way after 200,000)
        expected = a**n * 3.0 + b * (1 - a**n) / (1 - a)
        assert _fixed_work(n, 3.0) == pytest.approx(expected, rel=1e-9)
    assert _fixed_work(200_000, 3.0) < 2.97
    for bad in (0.0, -5.0, float("nan")):
        with pytest.raises(ValueError, match="`median_us` must be a finite number > 0"):
            fixed_work_iterations(bad)
