"""The identification report: each test's data beside the fitted model's simulation with the residuals, the
parameter table with standard errors and statuses, the correlations and the collinear pairs, the static torque
balance, and the closed-loop check (the NMPC on the fitted model beside the NMPC on the reference parameters,
on the leg the data came from). Fed plain data (:class:`IdReportData`), as ``report.md`` / ``report.html``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ..results import TrialResult
from .document import (
    MISSING,
    Block,
    Bullets,
    DocTable,
    Heading,
    Paragraph,
    figure_blocks,
    fmt,
    fmt_g as _g,
    write_document,
)
from .figures import plot_comparison, save_figure

__all__ = ["ParameterRow", "TestTrace", "BalanceRow", "IdReportData", "write_identification_report", "plot_test"]


@dataclass(frozen=True)
class ParameterRow:
    """One row of the parameter table.

    Attributes
    ----------
    name, unit : str
        Parameter and unit.
    value : float
        Estimate.
    se : float or None
        Standard error.
    status, note : str
        Status (``measured``, ``conditional``, ``fixed``, ``bound``, ``input``, ``template``) and why.
    reference : float or None
        The true value where the data were simulated (None on a rig).
    """

    name: str
    unit: str
    value: float
    se: float | None
    status: str
    note: str
    reference: float | None = None


@dataclass(frozen=True)
class TestTrace:
    """One test's data and the fitted model's prediction, phase by phase.

    Attributes
    ----------
    test : str
        The test.
    channel : str
        ``angle`` (free leg, deg) or ``torque`` (locked, N m) per phase.
    phases : list of (str, ndarray, ndarray, ndarray)
        ``(label, t [s], measured, predicted)`` in the channel's unit (deg or N m).
    rms : float
        RMS residual (deg or N m).
    """

    test: str
    channel: str
    phases: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]
    rms: float


@dataclass(frozen=True)
class BalanceRow:
    """The static torque balance at one angle, fitted and reference.

    Attributes
    ----------
    angle_deg : float
        Angle [deg].
    torque_Nm, reference_torque_Nm : float
        Torque the muscle must give to hold the angle [N m] (gravity and passive elasticity).
    current_mA, reference_current_mA : float
        Current that holds it [mA].
    """

    angle_deg: float
    torque_Nm: float
    reference_torque_Nm: float | None
    current_mA: float
    reference_current_mA: float | None


@dataclass(frozen=True)
class IdReportData:
    """What the identification report shows.

    Attributes
    ----------
    title : str
        Title.
    summary : list of str
        Facts of the fit (data, plant, template, delay, simulations, time).
    reference_label : str
        What the reference column is ("true value", or empty on a rig).
    parameters : list of ParameterRow
        The parameter table.
    correlation_names : list of str
        Parameters of ``correlation``.
    correlation : ndarray
        The final fit's correlation matrix.
    collinear : list of (str, str, str, float)
        Nearly collinear pairs per stage ``(data, a, b, r)``.
    traces : list of TestTrace
        Each test's data and prediction.
    balance : list of BalanceRow
        Static torque balance.
    closed_loop : list of (str, TrialResult)
        Closed-loop check trials with their labels.
    closed_loop_note : str
        What the closed-loop check compares.
    """

    title: str
    summary: list[str]
    reference_label: str
    parameters: list[ParameterRow]
    correlation_names: list[str]
    correlation: np.ndarray
    collinear: list[tuple[str, str, str, float]]
    traces: list[TestTrace]
    balance: list[BalanceRow]
    closed_loop: list[tuple[str, TrialResult]] = field(default_factory=list)
    closed_loop_note: str = ""


def plot_test(trace: TestTrace) -> Figure:
    """A test's data (dots) and the fitted model (line) per phase, with the residuals below.

    Parameters
    ----------
    trace : TestTrace
        The test.
    """
    fig = Figure(figsize=(8.0, 5.0), layout="constrained")
    ax, res = fig.subplots(2, 1, sharex=True, height_ratios=(3, 1))
    unit = "deg" if trace.channel == "angle" else "N m"
    for i, (label, t, meas, pred) in enumerate(trace.phases):
        c = f"C{i % 10}"
        # the samples (thousands of markers) as an image inside the SVG: the same picture, a fraction of the
        # file and of the time to write it; the model's curves stay vectors
        ax.plot(t, meas, ".", ms=1.5, color=c, alpha=0.5, label=f"{label} data" if i < 6 else None, rasterized=True)
        ax.plot(t, pred, "-", lw=1.0, color=c, label=f"{label} model" if i < 6 else None)
        res.plot(t, meas - pred, ".", ms=1.0, color=c, rasterized=True)
    ax.set_ylabel(f"{trace.channel} [{unit}]")
    ax.set_title(f"{trace.test}: data and fitted model (RMS residual {trace.rms:.3g} {unit})")
    ax.legend(fontsize=7, ncols=2)
    res.set_ylabel(f"residual [{unit}]")
    res.set_xlabel("t [s]")
    return fig


def _plot_correlation(names: list[str], corr: np.ndarray) -> Figure:
    fig = Figure(figsize=(6.5, 5.5), layout="constrained")
    ax = fig.subplots()
    im = ax.imshow(corr, vmin=-1, vmax=1, cmap="RdBu_r")
    ax.set_xticks(range(len(names)), names, rotation=90, fontsize=7)
    ax.set_yticks(range(len(names)), names, fontsize=7)
    fig.colorbar(im, ax=ax, label="correlation")
    ax.set_title("Correlation of the final fit's parameters")
    return fig


def _parameter_table(d: IdReportData) -> DocTable:
    cols = ["parameter", "unit", "estimate", "standard error", "relative", "status"]
    if d.reference_label:
        cols += [d.reference_label, "error / SE"]
    cols.append("note")
    rows = []
    for p in d.parameters:
        rel = None if p.se is None or p.value == 0 else 100 * p.se / abs(p.value)
        row = [p.name, p.unit, _g(p.value, 4), _g(p.se, 3), MISSING if rel is None else f"{rel:.2g} %", p.status]
        if d.reference_label:
            z = None if (p.se is None or p.reference is None or p.se == 0) else (p.value - p.reference) / p.se
            row += [_g(p.reference, 4), _g(z, 2)]
        row.append(p.note or "")
        rows.append(tuple(row))
    return DocTable(
        "Identified parameters (standard errors from the cluster-robust covariance of the fit)",
        tuple(cols),
        tuple(rows),
    )


def _balance_table(d: IdReportData) -> DocTable:
    rows = []
    for b in d.balance:
        dt = None if b.reference_torque_Nm in (None, 0) else 100 * (b.torque_Nm / b.reference_torque_Nm - 1)
        dc = None if b.reference_current_mA in (None, 0) else 100 * (b.current_mA / b.reference_current_mA - 1)
        rows.append(
            (
                f"{b.angle_deg:g} deg",
                fmt(b.torque_Nm),
                fmt(b.reference_torque_Nm),
                MISSING if dt is None else f"{dt:+.2f} %",
                fmt(b.current_mA),
                fmt(b.reference_current_mA),
                MISSING if dc is None else f"{dc:+.2f} %",
            )
        )
    return DocTable(
        "Static torque balance: torque the muscle must give to hold the angle, and the current that does",
        ("angle", "torque [N m]", "reference", "difference", "current [mA]", "reference", "difference"),
        tuple(rows),
    )


def _closed_loop_table(d: IdReportData) -> DocTable:
    rows = []
    for label, r in d.closed_loop:
        m = r.metrics
        rows.append(
            (
                label,
                ", ".join(fmt(v) for v in m.transient_rms_deg) or MISSING,
                ", ".join(fmt(v) for v in m.ssrms_deg) or MISSING,
                fmt(m.rms_current_mA),
            )
        )
    return DocTable(
        "Closed-loop check: regulation protocol on the leg the data came from",
        ("controller", "transient RMS [deg]", "SSRMS [deg]", "RMS current [mA]"),
        tuple(rows),
    )


def write_identification_report(out_dir: str | Path, data: IdReportData) -> tuple[Path, Path]:
    """Write ``report.md`` and ``report.html`` (and the figures under ``figures/``) of an identification.

    Parameters
    ----------
    out_dir : str or Path
        Folder (created if missing).
    data : IdReportData
        What to show.

    Returns
    -------
    tuple of Path
        ``(report.md, report.html)``.
    """
    out = Path(out_dir)
    fig_dir = out / "figures"
    figures: dict[str, Sequence[Path]] = {}
    for tr in data.traces:
        figures[f"{tr.test}: data, fitted model and residuals"] = save_figure(
            plot_test(tr), fig_dir / f"test_{tr.test}"
        )
    if len(data.correlation_names) >= 2:
        figures["Correlation matrix of the final fit"] = save_figure(
            _plot_correlation(data.correlation_names, data.correlation), fig_dir / "correlation"
        )
    if data.closed_loop:
        figures["Closed-loop check (regulation)"] = save_figure(
            plot_comparison(
                [r for _, r in data.closed_loop],
                [lab for lab, _ in data.closed_loop],
                title="closed-loop check: regulation",
            ),
            fig_dir / "closed_loop",
        )
    blocks: list[Block] = [
        Heading(1, data.title),
        Bullets(tuple(data.summary)),
        Heading(2, "Parameters"),
        _parameter_table(data),
    ]
    not_id = [p for p in data.parameters if p.status in ("fixed", "conditional", "undetermined", "bound")]
    blocks.append(Heading(2, "Identifiability"))
    if not_id:
        blocks.append(Paragraph("Not measured as such by these data (never returned as if they were):"))
        blocks.append(Bullets(tuple(f"{p.name} ({p.status}): {p.note}" for p in not_id)))
    else:
        blocks.append(Paragraph("Every fitted parameter was determined by the data."))
    if data.collinear:
        blocks.append(
            Paragraph("Nearly collinear pairs in each stage's fit with all its parameters free, and in the joint fit:")
        )
        blocks.append(Bullets(tuple(f"{d}: {a} and {b}, correlation {r:+.3f}" for d, a, b, r in data.collinear)))
    blocks += [
        Heading(2, "Residuals"),
        DocTable(
            "RMS residual of the fitted model per test",
            ("test", "channel", "RMS residual"),
            tuple((t.test, t.channel, f"{t.rms:.3g} {'deg' if t.channel == 'angle' else 'N m'}") for t in data.traces),
        ),
    ]
    if data.balance:
        blocks += [Heading(2, "Static torque balance"), _balance_table(data)]
    if data.closed_loop:
        blocks += [Heading(2, "Closed-loop check"), Paragraph(data.closed_loop_note), _closed_loop_table(data)]
    blocks += figure_blocks(figures, out)
    return write_document(out, blocks)
