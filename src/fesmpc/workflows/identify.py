"""``fesmpc identify``: fit a battery's data, write the participant file, check it in closed loop, and write
the identification report.

The closed-loop check runs the ``regulation`` protocol with the NMPC built on the fitted participant,
controlling the leg the data came from in simulation (``--participant fitted.toml --plant-participant
TRUE``), beside the NMPC built on the reference parameters: the true ones for data from the exact plant, the
nominal file for data from the virtual participant (whose own truth a lab would not know). For data from a
rig, where the true leg is unknown, it runs the fitted NMPC on the fitted model's virtual participant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ..analysis.idreport import BalanceRow, IdReportData, ParameterRow, TestTrace, write_identification_report
from ..errors import InputError, PathExistsError
from ..experiments.run import run_protocol
from ..identification import BatteryData, FitOptions, IdentificationResult, SegmentInputs, identify, load_battery
from ..identification.predict import release_window
from ..identification.result import UNITS, static_balance
from ..model import Participant, load_participant
from ..results import TrialResult

__all__ = ["IdentifyConfig", "IdentifyOutcome", "run_identify", "truth_of"]

#: The plants of a battery's metadata that simulated a known leg (what :func:`truth_of` names one for).
_SIMULATED: dict[str, Literal["exact", "virtual"]] = {"exact": "exact", "virtual": "virtual"}


@dataclass(frozen=True)
class IdentifyConfig:
    """What ``fesmpc identify`` does.

    Attributes
    ----------
    data : str
        The battery folder.
    out : str
        Participant file to write (``.toml``).
    report : str or None
        Report folder (default: next to ``out``, named ``<stem>_report``).
    segment : SegmentInputs or None
        Shank-foot mass, centre of mass and inertia (None: the template's).
    template : str
        Template participant (starting values, literature values, weights).
    name : str or None
        Name of the fitted participant (default: the file's stem).
    closed_loop : bool
        Run the closed-loop check.
    overwrite : bool
        Replace an existing participant file and report.
    """

    data: str
    out: str
    report: str | None = None
    segment: SegmentInputs | None = None
    template: str = "P1"
    name: str | None = None
    closed_loop: bool = True
    overwrite: bool = False


@dataclass(frozen=True)
class IdentifyOutcome:
    """What ``fesmpc identify`` produced.

    Attributes
    ----------
    result : IdentificationResult
        The fit.
    participant_file : Path
        The participant file written.
    report : tuple of Path
        ``(report.md, report.html)``.
    closed_loop : list of (str, TrialResult)
        The closed-loop check's trials.
    """

    result: IdentificationResult
    participant_file: Path
    report: tuple[Path, Path]
    closed_loop: list[tuple[str, TrialResult]]


def truth_of(metadata: dict[str, Any]) -> str | None:
    """The participant (name or file) whose leg simulated a battery, or None for data from a rig.

    Parameters
    ----------
    metadata : dict
        A battery trial's metadata.
    """
    if metadata.get("plant") not in ("exact", "virtual"):
        return None
    return metadata.get("plant_participant_source") or metadata.get("plant_participant")


def _reference_value(truth: Participant, plant: str, seed: int, name: str) -> float | None:
    if name == "I_thr_mA":
        return truth.stimulation.I_thr_mA
    if name == "I_sat_mA":
        return truth.stimulation.I_sat_mA
    if plant == "virtual":
        from ..plant import virtual_params

        return float(getattr(virtual_params(truth, seed), name))
    return float(getattr(truth.params, name))


def _traces(result: IdentificationResult) -> list[TestTrace]:
    out = []
    for test, units in result.predictions().items():
        td = result.battery[test]
        phases = []
        free = test in ("pendulum", "dynamic")
        scale = math.degrees(1.0) if free else 1.0
        for unit, meas, pred in units:
            for i, m, p in zip(unit.phases, meas, pred):
                ph = td.phases[i]
                start = sum(len(td.phases[j]) for j in range(i)) + (
                    release_window(ph.theta, td.dt)[0] if ph.setup == "release" else 0
                )
                t = (start + np.arange(len(m))) * td.dt
                label = f"phase {i} ({ph.setup}{'' if ph.angle is None else f' {math.degrees(ph.angle):.0f} deg'})"
                phases.append((label, t, m * scale, p * scale))
        rms = result.residual_rms.get(test, float("nan")) * scale
        out.append(TestTrace(test, "angle" if free else "torque", phases, rms))
    return out


def _closed_loop(
    fitted: Participant, truth_src: str | None, plant: str, seed: int
) -> tuple[list[tuple[str, TrialResult]], str]:
    if truth_src is None:
        r = run_protocol("regulation", fitted, plant="virtual", seed=seed)
        return [("NMPC on the fitted model (its own virtual participant)", r)], (
            "The data came from a rig, whose true leg is unknown: the fitted NMPC regulates the fitted model's "
            f"virtual participant (seed {seed})."
        )
    simulated = _SIMULATED[plant]  # a leg is known (truth_src) only for data from a simulated plant
    a = run_protocol("regulation", fitted, plant=simulated, plant_participant=truth_src, seed=seed)
    b = run_protocol("regulation", truth_src, plant=simulated, seed=seed)
    ref = "true parameters" if plant == "exact" else "nominal participant file"
    note = (
        f"Both NMPCs control the leg the data came from ({plant} plant of {Path(truth_src).stem}, seed {seed}): "
        f"one built on the fitted participant, one on the {ref}."
    )
    return [("NMPC on the fitted model", a), (f"NMPC on the {ref}", b)], note


def _output_paths(cfg: IdentifyConfig) -> tuple[Path, Path]:
    """The participant file and the report folder of ``cfg``; refused where they would replace something
    without ``overwrite``."""
    out = Path(cfg.out)
    if out.suffix != ".toml":
        raise InputError(f"--out must be a .toml participant file, got {out}")
    report_dir = Path(cfg.report) if cfg.report else out.with_name(f"{out.stem}_report")
    if not cfg.overwrite:
        if out.exists():
            raise PathExistsError(f"{out} exists; choose another path or pass --overwrite")
        if report_dir.exists() and any(report_dir.iterdir()):
            raise PathExistsError(f"report folder {report_dir} is not empty; choose another or pass --overwrite")
    return out, report_dir


def _parameter_rows(
    result: IdentificationResult, truth: Participant | None, plant: str, seed: int
) -> list[ParameterRow]:
    """The report's row of each estimate, with the reference value where the leg is known."""
    return [
        ParameterRow(
            n,
            UNITS.get(n, ""),
            e.value,
            e.se,
            e.status,
            e.note,
            None if truth is None else _reference_value(truth, plant, seed, n),
        )
        for n, e in result.estimates.items()
    ]


def _balance_rows(fitted: Participant, truth: Participant | None) -> list[BalanceRow]:
    """The report's static balance at each angle: the fitted participant's, beside the known leg's."""
    balance = []
    fb = static_balance(fitted)
    tb = static_balance(truth) if truth is not None else {}
    for a, v in fb.items():
        r = tb.get(a)
        balance.append(
            BalanceRow(
                a,
                v["torque_Nm"],
                None if r is None else r["torque_Nm"],
                v["current_mA"],
                None if r is None else r["current_mA"],
            )
        )
    return balance


def _summary(
    battery: BatteryData, result: IdentificationResult, plant: str, seed: int, truth_src: str | None, out: Path
) -> list[str]:
    """The report's summary lines: the data, the template, the delay, the fit's cost and the file written."""
    return [
        f"data: {battery.folder} ({', '.join(battery.tests)}), plant {plant}"
        + (f", seed {seed}" if plant == "virtual" else "")
        + (f", leg of {truth_src}" if truth_src else ""),
        f"template: {result.template.name}; segment inputs: {result.estimates['m'].note}",
        f"electromechanical delay: {1e3 * result.delay_s:.0f} ms "
        f"(grid resolution {1e3 * result.delay_resolution_s:.0f} ms)",
        f"fit: {result.simulations} model simulations ({result.samples_simulated} samples) in {result.elapsed_s:.1f} s",
        f"participant file: {out}",
    ]


def run_identify(cfg: IdentifyConfig, *, progress: bool = False) -> IdentifyOutcome:
    """Fit, write the participant file, run the closed-loop check and write the report.

    Parameters
    ----------
    cfg : IdentifyConfig
        What to do.
    progress : bool
        Print what is being done.
    """
    out, report_dir = _output_paths(cfg)
    battery = load_battery(cfg.data)
    meta = battery.metadata
    name = cfg.name or out.stem
    if progress:
        print(f"fitting {len(battery.tests)} tests from {battery.folder} ...", flush=True)
    truth_src = truth_of(meta)
    truth = load_participant(truth_src) if truth_src else None  # before anything is written
    plant = str(meta.get("plant"))
    seed = meta.get("seed", 0)
    if not isinstance(seed, int) or seed < 0:
        raise InputError(f"{battery.folder}: the tests' metadata has seed {seed!r}, not a non-negative integer")
    result = identify(battery, FitOptions(segment=cfg.segment, template=cfg.template, name=name))
    out.parent.mkdir(parents=True, exist_ok=True)
    result.write(out)
    fitted = load_participant(out)
    rows = _parameter_rows(result, truth, plant, seed)
    balance = _balance_rows(fitted, truth)
    closed: list[tuple[str, TrialResult]] = []
    note = ""
    if cfg.closed_loop:
        if progress:
            print("closed-loop check (regulation) ...", flush=True)
        closed, note = _closed_loop(fitted, truth_src, plant, seed)
    data = IdReportData(
        title=f"Identification of {name}",
        summary=_summary(battery, result, plant, seed, truth_src, out)
        + [f"data repaired: {r}" for r in battery.repairs],
        reference_label="" if truth is None else ("true value" if plant == "exact" else "virtual participant's value"),
        parameters=rows,
        correlation_names=result.correlation_names,
        correlation=result.correlation,
        collinear=result.collinear,
        traces=_traces(result),
        balance=balance,
        closed_loop=closed,
        closed_loop_note=note,
    )
    md_html = write_identification_report(report_dir, data)
    return IdentifyOutcome(result, out, md_html, closed)
