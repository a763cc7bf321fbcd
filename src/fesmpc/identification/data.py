"""A battery's data: the trial folders ``fesmpc collect-id`` (or ``fesmpc run id-... --out``) wrote, checked.

Each test is a trial folder (``timeseries.csv``, ``metadata.json``) whose metadata has an ``identification``
table (the test, and each phase's start, end, setup and angle). :func:`load_battery` reads every such folder
under a directory and refuses, naming the file and what is wrong: a required test missing, a test twice, a
phase with NaN in a channel the fit uses (the angle; the torque of a locked phase), a record shorter than its
phases, too short a phase.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..results import TimeSeries

__all__ = ["PhaseData", "TestData", "BatteryData", "BatteryDataError", "load_battery", "REQUIRED_TESTS"]

#: Tests the fit needs; ``fatigue`` is optional.
REQUIRED_TESTS: tuple[str, ...] = ("pendulum", "recruitment", "force_angle", "activation", "dynamic")
#: Columns of ``timeseries.csv`` the fit reads.
NEEDED_COLUMNS: tuple[str, ...] = ("t_s", "theta_meas_deg", "current_mA", "torque_Nm")
#: Shortest phase the fit accepts [s].
MIN_PHASE_S = 1.0
#: The longest run of NaN torque samples in an isometric phase that loading interpolates [samples] (50 ms at
#: 100 Hz: a dropped load-cell reading or two, well inside the muscle's activation time constant, about 0.16 s);
#: a longer run is a channel that stopped, and refuses the test.
MAX_TORQUE_GAP = 5


class BatteryDataError(InputError):
    """A battery's data cannot be fitted; the message names the file and what is missing or wrong."""


@dataclass(frozen=True)
class PhaseData:
    """The samples of one phase.

    Attributes
    ----------
    setup : str
        ``locked``, ``release`` or ``free``.
    angle : float or None
        Lock or release angle [rad].
    theta : ndarray
        Measured angle [rad].
    current_mA : ndarray
        Current sent in each period [mA].
    torque : ndarray
        Load-cell torque [N m] (NaN where not measured).
    """

    setup: str
    angle: float | None
    theta: np.ndarray
    current_mA: np.ndarray
    torque: np.ndarray

    def __len__(self) -> int:
        return len(self.theta)


@dataclass(frozen=True)
class TestData:
    """One test of the battery.

    Attributes
    ----------
    test : str
        Which test (``pendulum`` ... ``fatigue``).
    source : Path
        Its trial folder.
    dt : float
        Sampling period [s].
    phases : tuple of PhaseData
        Its phases in order.
    metadata : dict
        The trial's metadata.
    repairs : tuple of str
        What loading changed in the data, for the fit report (short runs of NaN torque interpolated).
    """

    test: str
    source: Path
    dt: float
    phases: tuple[PhaseData, ...]
    metadata: dict[str, Any] = field(repr=False)
    repairs: tuple[str, ...] = ()

    @property
    def n_samples(self) -> int:
        """Samples in all phases."""
        return sum(len(p) for p in self.phases)

    @property
    def top_mA(self) -> float:
        """Largest current sent [mA]."""
        return float(max((p.current_mA.max() for p in self.phases if len(p)), default=0.0))


@dataclass(frozen=True)
class BatteryData:
    """The tests of a battery, by test name.

    Attributes
    ----------
    tests : dict of str to TestData
        The tests found.
    folder : Path
        Where they were read from.
    """

    tests: dict[str, TestData]
    folder: Path

    def __getitem__(self, test: str) -> TestData:
        return self.tests[test]

    def __contains__(self, test: object) -> bool:
        return test in self.tests

    @property
    def repairs(self) -> list[str]:
        """What loading changed in the data of every test (for the fit report)."""
        return [r for t in self.tests.values() for r in t.repairs]

    @property
    def metadata(self) -> dict[str, Any]:
        """The first test's metadata (participant, plant, seed: the same for the whole battery)."""
        return next(iter(self.tests.values())).metadata


_SETUPS = ("locked", "release", "free")


def _phase_bounds(mp: Path, ident: Any) -> list[dict[str, Any]]:
    """The ``identification.phases`` of a metadata file, checked."""
    from ..experiments.idprotocols import TESTS

    if not isinstance(ident, dict) or ident.get("test") not in TESTS:
        raise BatteryDataError(
            f"{mp}: identification.test must be one of {', '.join(TESTS)} "
            f"(got {ident.get('test') if isinstance(ident, dict) else ident!r})"
        )
    bounds = ident.get("phases")
    if not isinstance(bounds, list) or not bounds:
        raise BatteryDataError(f"{mp}: identification.phases must be a non-empty list")
    for i, b in enumerate(bounds):
        ok = (
            isinstance(b, dict)
            and b.get("setup") in _SETUPS
            and all(isinstance(b.get(k), (int, float)) and math.isfinite(b[k]) for k in ("start_s", "end_s"))
            and b["end_s"] > b["start_s"] >= 0
            and (b.get("angle_deg") is None or isinstance(b["angle_deg"], (int, float)))
        )
        if not ok:
            raise BatteryDataError(
                f"{mp}: identification.phases[{i}] needs setup ({', '.join(_SETUPS)}), "
                f"0 <= start_s < end_s and a numeric angle_deg or none (got {b!r})"
            )
    return bounds


def _fill_torque_gaps(torque: np.ndarray, t: np.ndarray, csv: Path, phase: Any) -> tuple[np.ndarray, str]:
    """An isometric phase's torque with its short runs of NaN (a dropped load-cell reading) interpolated
    linearly between the samples either side, and the note for the fit report; a run longer than
    :data:`MAX_TORQUE_GAP` samples refuses the test, naming the samples."""
    bad = ~np.isfinite(torque)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], bad.astype(np.int8), [0]])))
    runs = list(zip(edges[::2], edges[1::2]))  # [start, end) of each run of NaN
    longest = max(runs, key=lambda r: r[1] - r[0])
    if longest[1] - longest[0] > MAX_TORQUE_GAP:
        a, b = longest
        raise BatteryDataError(
            f"{csv}: column torque_Nm has {b - a} NaN samples in a row in isometric phase {phase} "
            f"(t = {t[a]:g} to {t[b - 1]:g} s): more than the {MAX_TORQUE_GAP} the fit interpolates "
            "(a load cell that stopped, not a dropped reading); repeat the test"
        )
    good = np.flatnonzero(~bad)
    filled = torque.copy()
    filled[bad] = np.interp(np.flatnonzero(bad), good, torque[good])  # at an end: the nearest reading
    where = ", ".join(f"{t[a]:g} s" if b - a == 1 else f"{t[a]:g}-{t[b - 1]:g} s" for a, b in runs)
    return filled, (
        f"{csv.parent.name}, phase {phase}: {int(bad.sum())} NaN torque sample(s) interpolated (at {where})"
    )


def _load_test(folder: Path, meta: dict[str, Any]) -> TestData:
    ident = meta["identification"]
    bounds = _phase_bounds(folder / "metadata.json", ident)
    test = ident["test"]
    stop = meta.get("stop_reason", "completed")
    if stop != "completed":
        raise BatteryDataError(f"{folder}: test {test!r} stopped early ({stop}); run it again")
    csv = folder / "timeseries.csv"
    if not csv.is_file():
        raise BatteryDataError(f"{folder}: no timeseries.csv (a trial folder as fesmpc run --out writes it)")
    with open(csv, newline="") as fh:
        header = fh.readline().strip().split(",")
    missing = [c for c in NEEDED_COLUMNS if c not in header]
    if missing:
        raise BatteryDataError(
            f"{csv}: column(s) {', '.join(missing)} missing (the fit needs {', '.join(NEEDED_COLUMNS)})"
        )
    try:
        series = TimeSeries.read_csv(csv)
    except (ValueError, IndexError, TypeError) as err:
        raise BatteryDataError(f"{csv}: not a time series fesmpc wrote ({err})") from None
    if len(series) < 2:
        raise BatteryDataError(f"{csv}: too short a record ({len(series)} samples)")
    dt = float(np.median(np.diff(series.t)))
    if not (math.isfinite(dt) and 0 < dt <= 0.1):
        raise BatteryDataError(f"{csv}: column t_s is not a sampling grid (median step {dt!r} s)")
    phases = []
    repairs: list[str] = []
    for b in bounds:
        i = b.get("index")
        m = series.window(b["start_s"], b["end_s"])
        n_expected = int(round((b["end_s"] - b["start_s"]) / dt))
        if m.sum() < n_expected:
            raise BatteryDataError(
                f"{csv}: phase {i} should have {n_expected} samples "
                f"({b['start_s']:g}-{b['end_s']:g} s), the record has {int(m.sum())}: too short "
                "(or samples skipped by a late real-time loop)"
            )
        steps = np.diff(series.t[m])
        if steps.size and not np.allclose(steps, dt, rtol=0.01):
            raise BatteryDataError(
                f"{csv}: phase {i} has gaps in column t_s (a sample skipped at "
                f"t = {series.t[m][1:][~np.isclose(steps, dt, rtol=0.01)][0]:g} s); the fit "
                "needs every sample"
            )
        if n_expected * dt < MIN_PHASE_S:
            raise BatteryDataError(
                f"{csv}: phase {i} lasts {n_expected * dt:g} s, below the {MIN_PHASE_S:g} s the fit needs"
            )
        theta, current, torque = series.theta[m], series.current_mA[m], series.torque[m]
        for name, col, values in (("angle", "theta_meas_deg", theta), ("current", "current_mA", current)):
            bad = np.flatnonzero(~np.isfinite(values))
            if bad.size:
                raise BatteryDataError(
                    f"{csv}: column {col} has {bad.size} NaN sample(s) in phase {i} "
                    f"(first at t = {series.t[m][bad[0]]:g} s); the fit needs every {name} sample"
                )
        if b["setup"] == "locked":
            bad = np.flatnonzero(~np.isfinite(torque))
            if bad.size == torque.size:
                raise BatteryDataError(
                    f"{csv}: phase {i} is isometric (arm locked) but column torque_Nm has no "
                    "samples: the test needs the rig's torque channel"
                )
            if bad.size:
                torque, note = _fill_torque_gaps(torque, series.t[m], csv, i)
                repairs.append(note)
        angle = b.get("angle_deg")
        phases.append(PhaseData(b["setup"], None if angle is None else math.radians(angle), theta, current, torque))
    return TestData(test, folder, dt, tuple(phases), meta, tuple(repairs))


def load_battery(folder: str | Path, *, required: tuple[str, ...] = REQUIRED_TESTS) -> BatteryData:
    """Read and check every identification trial under ``folder`` (its sub-folders, or itself).

    Parameters
    ----------
    folder : str or Path
        A battery folder (as ``fesmpc collect-id --out`` writes it).
    required : tuple of str
        Tests that must be present.

    Raises
    ------
    BatteryDataError
        Naming the file and what is missing or wrong.
    """
    root = Path(folder)
    if not root.is_dir():
        raise BatteryDataError(f"battery folder {root} does not exist")
    tests: dict[str, TestData] = {}
    candidates = [root] + sorted(p for p in root.iterdir() if p.is_dir())
    for d in candidates:
        mp = d / "metadata.json"
        if not mp.is_file():
            continue
        try:
            meta = json.loads(mp.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise BatteryDataError(f"{mp}: not valid JSON ({err})") from None
        if not isinstance(meta, dict) or "identification" not in meta:
            continue  # a controller trial beside the battery: not ours
        td = _load_test(d, meta)
        if td.test in tests:
            raise BatteryDataError(f"test {td.test!r} appears twice: {tests[td.test].source} and {d}; keep one")
        tests[td.test] = td
    for key in ("participant", "plant", "seed"):
        values = {str(td.metadata.get(key)) for td in tests.values()}
        if len(values) > 1:
            raise BatteryDataError(
                f"battery folder {root}: its tests differ in `{key}` ({', '.join(sorted(values))}): "
                "one battery is one participant on one leg"
            )
    missing = [t for t in required if t not in tests]
    if missing:
        found = ", ".join(sorted(tests)) or "none"
        raise BatteryDataError(
            f"battery folder {root}: test(s) {', '.join(missing)} missing (found: {found}); "
            "run them with fesmpc collect-id or fesmpc run id-<test> --out"
        )
    return BatteryData(tests, root)
