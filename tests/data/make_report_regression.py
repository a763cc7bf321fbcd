"""Record the numbers of the full ``fesmpc reproduce`` report in ``report_regression.json`` (beside this file).

Run from the repository root::

    python tests/data/make_report_regression.py

It runs the full reproduce (30 trials, ~30 s), loads every trial back from ``runs/`` and writes our column of
every cell of Tables 4.1-4.3 and of the fatigue tables at full precision (the numbers of
:func:`fesmpc.analysis.tables`). ``tests/test_reproduce.py`` reruns the reproduce and compares every value with
:data:`REL_TOL`; ``tests/test_experiments.py`` compares single trials with the same file.

When regenerating is legitimate: only after a change that is *meant* to change the experiments' numbers (a
model, controller, estimator, plant or protocol change, a fixed bug in a metric), or a move to a platform whose
floating point gives other last digits; say which in the commit and look at the diff of the JSON. Never to make
a failing regression test pass without knowing why its numbers moved: that is what the test is there to catch.

The tests import this file for :func:`report_numbers`, :func:`flatten`, :data:`CONFIG` and :data:`REL_TOL`, so
the recorded and the checked numbers are gathered the same way.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path
from typing import Any

from fesmpc.analysis import tables
from fesmpc.results import TrialResult
from fesmpc.workflows.reproduce import ReproduceConfig, reproduce

__all__ = ["CONFIG", "REL_TOL", "ABS_TOL", "PATH", "report_numbers", "flatten", "run_full", "load", "main"]

#: The file the numbers are recorded in.
PATH = Path(__file__).with_name("report_regression.json")
#: The reproduce that is recorded: ``fesmpc reproduce``'s defaults (3 participants, 4 protocols, both plants,
#: 5 NMPC iterations, seed 0).
CONFIG: dict[str, Any] = {
    "participants": ["P1", "P2", "P3"],
    "protocols": ["regulation", "steps", "disturbance", "fatigue"],
    "plants": ["exact", "virtual"],
    "iterations": 5,
    "seed": 0,
}
#: Relative tolerance of the comparison, from what the numbers mean. The report prints them to 3 significant
#: figures, so the finest change a reader can see is half a unit of the third figure: 5e-4 relative (of a
#: mantissa of 9.99; up to 5e-3 of 1.00). The simulations are deterministic (seeded virtual participants, fixed
#: step, fixed iteration count, no wall-clock in the loop: two runs on one machine give the same bits), but a
#: closed loop of thousands of steps amplifies the last bits of another CPU or library build: 4e-5 was seen
#: (steps/P1/exact/ssrms_deg/2 with numpy 2.4.6, numba 0.68.1, scipy 1.17.1 against the recording machine).
#: 2e-4 sits 2.5 times below the finest printed half-unit and 5 times above that noise; a real change of an
#: experiment moves the numbers by far more (one NMPC iteration more or fewer per step moves the SSRMS of
#: regulation and steps, P1, exact plant, by 5e-4 to 5e-3; another seed of the virtual participant by 30 %
#: and more).
REL_TOL = 2e-4
#: Absolute floor [unit of the metric: deg, mA, N m, s] for numbers near zero (none of the report's is below
#: 1e-3), so that noise in a last digit of a tiny number is not a failure.
ABS_TOL = 1e-12

_WINDOW_METRICS = ("transient_rms_deg", "ssrms_deg")
_FATIGUE_METRICS = ("peak_torque_Nm", "ssrms_deg", "rms_current_mA", "ntt_s")
_PLANTS = ("virtual", "exact")


def report_numbers(results: list[TrialResult]) -> dict[str, Any]:
    """Our column of every cell of Tables 4.1-4.3 and the fatigue tables, by protocol, participant, plant
    (and controller), metric: lists of windows [deg], or the fatigue metrics [N m, deg, mA, s]; None where the
    report has no number."""
    t = tables(results)
    out: dict[str, Any] = {}
    for protocol in ("regulation", "steps", "disturbance"):
        out[protocol] = {
            p: {
                plant: ({m: list(cell[plant][m]) for m in _WINDOW_METRICS} if cell[plant] else None)
                for plant in _PLANTS
            }
            for p, cell in t[protocol].items()
        }
    out["fatigue"] = {
        p: {
            plant: (
                {
                    c: ({m: entry[plant][c][m] for m in _FATIGUE_METRICS} if entry[plant][c] else None)
                    for c in ("nmpc", "pid")
                }
                if entry[plant]
                else None
            )
            for plant in _PLANTS
        }
        for p, entry in t["fatigue"].items()
    }
    return out


def flatten(numbers: Any, prefix: str = "") -> dict[str, float | None]:
    """``{"regulation/P1/virtual/ssrms_deg/0": 0.29, ...}``: every number of :func:`report_numbers` by its path."""
    if isinstance(numbers, dict):
        return {k: v for key, sub in numbers.items() for k, v in flatten(sub, f"{prefix}{key}/").items()}
    if isinstance(numbers, list):
        return {k: v for i, sub in enumerate(numbers) for k, v in flatten(sub, f"{prefix}{i}/").items()}
    return {prefix.rstrip("/"): None if numbers is None else float(numbers)}


def run_full(out_dir: Path) -> list[TrialResult]:
    """Run the recorded reproduce into ``out_dir`` and load its trials back from ``runs/``."""
    cfg = ReproduceConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in CONFIG.items()})
    reproduce(out_dir, cfg, progress=False)
    return [TrialResult.load(d) for d in sorted((out_dir / "runs").iterdir())]


def load() -> dict[str, Any]:
    """The recorded file: ``config``, ``numbers`` (as :func:`report_numbers`)."""
    return json.loads(PATH.read_text(encoding="utf-8"))


def main() -> int:
    """Run the full reproduce and write :data:`PATH`."""
    with tempfile.TemporaryDirectory() as tmp:
        numbers = report_numbers(run_full(Path(tmp) / "out"))
    doc = {
        "generated_by": "tests/data/make_report_regression.py (see its docstring for when to regenerate)",
        "config": CONFIG,
        "numbers": numbers,
    }
    PATH.write_text(json.dumps(doc, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
    print(f"wrote {PATH}: {len(flatten(numbers))} numbers")
    return 0


if __name__ == "__main__":
    sys.exit(main())
