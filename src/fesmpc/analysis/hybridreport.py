"""The hybrid machine's section of the report (``fesmpc reproduce --hybrid``): its figures (angle, current,
motor torque and fitness over time; the motor-weight trade-off) and its tables and findings."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from ..errors import InputError
from ..results import TrialResult
from .document import Block, Bullets, DocTable, Heading, Paragraph, figure_blocks, fmt

__all__ = [
    "plot_hybrid",
    "plot_hybrid_tradeoff",
    "hybrid_summary",
    "hybrid_blocks",
    "tradeoff_curve",
    "fitness_on_curve",
]


def tradeoff_curve(
    rows: Sequence[Mapping[str, Any]], participant: str, fitness: str = "final_fitness"
) -> list[tuple[float, float, float]]:
    """The hybrid NMPC's ``(motor RMS torque [N m], fitness [-], motor weight)`` of ``participant``, sorted by
    torque.

    Parameters
    ----------
    rows : sequence of dict
        Trade-off rows (``fesmpc.workflows.hybrid.HybridData.tradeoff``).
    participant : str
        The participant's name.
    fitness : {"final_fitness", "mean_fitness", "min_fitness"}
        Which fitness: at the end, or the mean or the least over the regulation.
    """
    pts = [
        (float(r["motor_rms_Nm"]), float(r[fitness]), float(r["motor_weight"]))
        for r in rows
        if r["participant_name"] == participant and r["controller"] == "hybrid-nmpc" and r["motor_weight"] is not None
    ]
    return sorted(pts)


def fitness_on_curve(curve: Sequence[tuple[float, float, float]], motor_rms_Nm: float) -> float | None:
    """The curve's final fitness at ``motor_rms_Nm`` by linear interpolation; None outside its range.

    Parameters
    ----------
    curve : sequence of (float, float, float)
        From :func:`tradeoff_curve`.
    motor_rms_Nm : float
        The motor's RMS torque [N m] to read the curve at.
    """
    xs = [c[0] for c in curve]
    if len(curve) < 2 or not xs[0] <= motor_rms_Nm <= xs[-1]:
        return None
    return float(np.interp(motor_rms_Nm, xs, [c[1] for c in curve]))


def plot_hybrid(results: Sequence[TrialResult], labels: Sequence[str]) -> Figure:
    """Angle, stimulation current, motor torque and fitness over time of trials of protocol ``hybrid``.

    Parameters
    ----------
    results : sequence of TrialResult
        The trials (their series with the motor's columns).
    labels : sequence of str
        A legend label per trial.

    Returns
    -------
    matplotlib.figure.Figure
        Four panels sharing the time axis [s]: angle [deg] with the reference, current [mA], motor torque
        [N m], the leg's fitness [-].
    """
    if not results or len(results) != len(labels):
        raise InputError(f"plot_hybrid needs one label per trial, got {len(results)} trials, {len(labels)} labels")
    fig = Figure(figsize=(8.0, 8.0), layout="constrained")
    ax = fig.subplots(4, 1, sharex=True)
    s0 = results[0].series
    ax[0].plot(s0.t, np.degrees(s0.theta_ref), "k--", linewidth=1, label="reference")
    for i, (res, label) in enumerate(zip(results, labels)):
        s, c = res.series, f"C{i}"
        ax[0].plot(s.t, np.degrees(s.theta), color=c, linewidth=0.9, label=label)
        ax[1].plot(s.t, s.current_mA, color=c, linewidth=0.8)
        ax[2].plot(s.t, np.nan_to_num(s.motor_Nm), color=c, linewidth=0.8)
        ax[3].plot(s.t, s.mu_true, color=c, linewidth=0.9)
    for a, name in zip(ax, ("angle [deg]", "current [mA]", "motor torque [N m]", "fitness [-]")):
        a.set_ylabel(name)
        a.grid(True, linewidth=0.5, alpha=0.5)
    ax[0].invert_yaxis()  # up is extension, as in the chapter's figures
    ax[0].legend(fontsize=7, ncol=2)
    ax[3].set_xlabel("time [s]")
    return fig


def plot_hybrid_tradeoff(points: Sequence[Mapping[str, Any]]) -> Figure:
    """The muscle's fitness at the end against the motor's RMS torque: the hybrid NMPC as a curve over its motor
    weight, the switching controllers as points.

    Parameters
    ----------
    points : sequence of mapping
        Trade-off rows (:attr:`fesmpc.workflows.hybrid.HybridData.tradeoff`).

    Returns
    -------
    matplotlib.figure.Figure
        One panel per participant.
    """
    parts = list(dict.fromkeys(p["participant_name"] for p in points))
    if not parts:
        raise InputError("plot_hybrid_tradeoff needs at least one point, got none")
    fig = Figure(figsize=(3.6 * len(parts) + 0.6, 3.8), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(parts)))
    for ax, part in zip(axes, parts):
        curve = tradeoff_curve(points, part)
        ax.plot([c[0] for c in curve], [c[1] for c in curve], "o-", color="C3", label="hybrid NMPC")
        for x, y, w in curve:
            ax.annotate(f"{w:g}", (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7, color="C3")
        for label, marker, color in (("switching, PID", "s", "C1"), ("switching, NMPC", "^", "C2")):
            for p in points:
                if p["participant_name"] == part and p["label"] == label:
                    ax.plot(p["motor_rms_Nm"], p["final_fitness"], marker, color=color, markersize=8, label=label)
        ax.set_xlabel("motor RMS torque [N m]")
        ax.set_title(f"hybrid protocol, {part}")
        ax.grid(True, linewidth=0.5, alpha=0.5)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("fitness at the end [-]")
    return fig


def hybrid_summary(rows: Sequence[Mapping[str, Any]], tradeoff: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The findings' numbers: per participant (exact plant) whether stimulation alone lost the angle, the
    worst window of the others, the hybrid NMPC's worst deviation against the switching controllers' worst
    hand-over deviation, and the hybrid curve's fitness at each switching controller's motor effort.

    Parameters
    ----------
    rows : sequence of mapping
        The comparison's rows.
    tradeoff : sequence of mapping
        The trade-off rows.
    """
    out: dict[str, Any] = {}
    for part in dict.fromkeys(r["participant_name"] for r in rows):
        mine = {r["controller"]: r for r in rows if r["participant_name"] == part and r["plant"] == "exact"}
        if not mine:
            continue
        curve = tradeoff_curve(tradeoff, part)
        switching = [c for c in ("switching-pid", "switching-nmpc") if c in mine]
        at = {c: (mine[c]["final_fitness"], fitness_on_curve(curve, mine[c]["motor_rms_Nm"])) for c in switching}
        mean_curve = (
            tradeoff_curve(tradeoff, part, "mean_fitness") if all("mean_fitness" in r for r in tradeoff) else []
        )
        at_mean = {
            c: (mine[c].get("mean_fitness"), fitness_on_curve(mean_curve, mine[c]["motor_rms_Nm"])) for c in switching
        }
        out[part] = {
            "fes_only_worst_ssrms_deg": mine["nmpc"]["worst_ssrms_deg"] if "nmpc" in mine else math.nan,
            "worst_ssrms_deg": {c: r["worst_ssrms_deg"] for c, r in mine.items()},
            "hybrid_max_dev_deg": mine["hybrid-nmpc"]["max_dev_deg"] if "hybrid-nmpc" in mine else math.nan,
            "handover_dev_deg": {c: mine[c]["max_handover_dev_deg"] for c in at},
            "fitness_switching_vs_curve": at,
            "mean_fitness_switching_vs_curve": at_mean,
            "curve_ends": (curve[0], curve[-1]) if curve else None,
        }
    return out


def _table(rows: Sequence[Mapping[str, Any]], plant: str, labels: Sequence[str]) -> DocTable:
    body = []
    for r in sorted(
        (r for r in rows if r["plant"] == plant), key=lambda r: (r["participant_name"], labels.index(r["label"]))
    ):
        body.append(
            (
                f"{r['participant_name']} {r['label']}",
                fmt(r["worst_ssrms_deg"], 3),
                fmt(r["max_dev_deg"], 3),
                "—" if r["handovers"] is None else str(r["handovers"]),
                fmt(r["max_handover_dev_deg"], 3),
                fmt(r["rms_current_mA"], 3),
                fmt(r["motor_rms_Nm"], 3),
                fmt(r["time_on_fes_s"], 4),
                fmt(r["final_fitness"], 3),
            )
        )
    return DocTable(
        f"Protocol hybrid, {plant} plant",
        (
            "controller",
            "worst SSRMS [deg]",
            "max steady error [deg]",
            "hand-overs",
            "max hand-over error [deg]",
            "RMS current [mA]",
            "motor RMS [N m]",
            "time on FES [s]",
            "fitness at end",
        ),
        tuple(body),
    )


def _findings(s: Mapping[str, Any]) -> list[str]:
    lines = []
    for part, d in s.items():
        worst = ", ".join(f"{c} {fmt(v, 3)}" for c, v in d["worst_ssrms_deg"].items() if c != "nmpc")
        lines.append(
            f"{part}: stimulation alone ends with its worst window {fmt(d['fes_only_worst_ssrms_deg'], 3)} deg RMS "
            f"off; worst windows of the others (deg RMS): {worst}."
        )
        ho = ", ".join(f"{c} {fmt(v, 3)}" for c, v in d["handover_dev_deg"].items())
        lines.append(
            f"{part}: the hybrid NMPC's largest error in any steady window is {fmt(d['hybrid_max_dev_deg'], 3)} deg; "
            f"the switching controllers' largest within 2 s of a hand-over: {ho} deg."
        )
        for c, (fit, on_curve) in d["fitness_switching_vs_curve"].items():
            where = "outside the curve's range" if on_curve is None else f"the hybrid NMPC's curve {fmt(on_curve, 3)}"
            mean, mean_curve = d["mean_fitness_switching_vs_curve"].get(c, (None, None))
            also = (
                ""
                if mean is None or mean_curve is None
                else (f" (mean fitness over the trial {fmt(mean, 3)}; the curve's {fmt(mean_curve, 3)})")
            )
            lines.append(f"{part}: at the motor effort of {c}, its final fitness {fmt(fit, 3)}; {where}{also}.")
        if d["curve_ends"] is not None:
            lo, hi = d["curve_ends"]
            lines.append(
                f"{part}: motor weight {lo[2]:g} ends at fitness {fmt(lo[1], 3)} with {fmt(lo[0], 3)} N m RMS of "
                f"motor; weight {hi[2]:g} at fitness {fmt(hi[1], 3)} with {fmt(hi[0], 3)} N m."
            )
    return lines


def hybrid_blocks(
    rows: Sequence[Mapping[str, Any]],
    tradeoff: Sequence[Mapping[str, Any]],
    labels: Sequence[str],
    *,
    figures: Mapping[str, Sequence[str | Path]] | None = None,
    out_dir: Path | None = None,
) -> list[Block]:
    """The section's blocks: what ran, a table per plant, the trade-off table, the findings, the figures.

    Parameters
    ----------
    rows : sequence of mapping
        The comparison's rows (:attr:`fesmpc.workflows.hybrid.HybridData.rows`).
    tradeoff : sequence of mapping
        The trade-off rows.
    labels : sequence of str
        The controllers in table order.
    figures : mapping of str to sequence of path, optional
        Caption to a saved figure's files.
    out_dir : Path, optional
        The report's folder (figure paths are made relative to it).
    """
    plants = list(dict.fromkeys(r["plant"] for r in rows))
    swept = sorted(
        (r for r in tradeoff if r["motor_weight"] is not None), key=lambda r: (r["participant_name"], r["motor_weight"])
    )
    curve_rows = tuple(
        (r["participant_name"], f"{r['motor_weight']:g}", fmt(r["motor_rms_Nm"], 3), fmt(r["final_fitness"], 3),
         fmt(r["rms_current_mA"], 3), fmt(r["worst_ssrms_deg"], 3))
        for r in swept
    )  # fmt: skip
    blocks: list[Block] = [
        Heading(2, "Beyond the chapter: the hybrid machine (FES + knee motor)"),
        Paragraph(
            "Protocol hybrid (40 deg with 15 lb for 240 s, the fatigue model on), every participant: the NMPC on "
            "the stimulation alone, fatigue-based switching with a PID and with an NMPC on the active actuator, "
            "and the hybrid NMPC sharing the work (motor weight 1). A trial's steady-state value is its worst "
            "10 s window; the trade-off sweeps the hybrid NMPC's motor weight on the exact plant."
        ),
        *[_table(rows, plant, labels) for plant in plants],
        DocTable(
            "Hybrid NMPC over its motor weight (exact plant)",
            (
                "participant",
                "motor weight",
                "motor RMS [N m]",
                "fitness at end",
                "RMS current [mA]",
                "worst SSRMS [deg]",
            ),
            curve_rows,
        ),
        Heading(3, "Findings"),
        Bullets(tuple(_findings(hybrid_summary(rows, tradeoff)))),
    ]
    if figures:
        blocks.append(Heading(3, "Figures"))
        blocks.extend(figure_blocks(figures, out_dir or Path("."))[1:])
    return blocks
