"""Benchmark of the NMPC step against CasADi + IPOPT (same process). Run: python benchmarks/bench_nmpc.py"""

import json
import sys

from fesmpc.bench import BenchConfig, format_table, run_benchmark

if __name__ == "__main__":
    res = run_benchmark(BenchConfig(), progress=lambda s: print(f"... {s}", file=sys.stderr))
    if "--json" in sys.argv:
        print(json.dumps(res, indent=2))
    else:
        print(format_table(res))
