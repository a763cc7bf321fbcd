"""The benchmark compares like with like: its gradient projection and IPOPT solve the same OCP each step."""

import pytest

pytest.importorskip("casadi")

from fesmpc.bench import BenchConfig, run_benchmark  # noqa: E402


def test_converged_closed_loops_agree_through_reference_changes():
    # 120 steps: the reference changes every 30 steps, inside the 50-step horizon. If the two controllers saw
    # different references over their horizon (one previewing the change, one holding the current value), the
    # closed-loop costs would differ by tens of percent.
    res = run_benchmark(BenchConfig(steps=120, repeats=1))
    # (the closed-loop cost is not monotone in the per-step accuracy: a few iterations may come out a little
    # below the converged loop, so only the size of the difference is checked)
    for rule in ("adaptive", "bb"):
        for it in ("5", "10"):
            assert abs(res[rule][it]["cost_rel"]) < 1e-2, (rule, it)
    assert set(res["speedup_vs_ipopt"]) == {"2", "5"}
