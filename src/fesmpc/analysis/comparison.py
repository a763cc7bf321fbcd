"""The report's section beyond the chapter: the chapter's NMPC, the offset-free and fatigue-aware NMPC and the
PID side by side (tables of medians and worst cases over the virtual participant's seeds, findings computed
from them, the fatigue trade-off). Fed plain rows (:mod:`fesmpc.workflows.compare` makes them)."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .document import Block, Bullets, DocTable, Heading, Paragraph, figure_blocks, fmt

__all__ = ["tradeoff_points", "comparison_summary", "comparison_blocks"]

#: Protocols whose steady windows the offset-free NMPC is held to (below 0.5 deg in every window).
_TRACKING = ("regulation", "steps")
_TARGET_DEG = 0.5


def _median_worst(values: Sequence[float]) -> str:
    if not values:
        return "–"
    return f"{fmt(float(np.median(values)), 3)} ({fmt(float(np.max(values)), 3)})"


def tradeoff_points(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Medians over seeds of the fatigue protocol's trade-off trials.

    Parameters
    ----------
    rows : sequence of mapping
        Trade-off trials: ``participant_name``, ``label``, ``fatigue_weight`` (None for the chapter's NMPC and
        the PID), ``ssrms_deg`` (one window) [deg], ``ntt_s`` [s], ``rms_current_mA`` [mA].

    Returns
    -------
    list of dict
        One per (participant, label, weight): ``participant_name``, ``label``, ``fatigue_weight``,
        ``ssrms_deg``, ``ntt_s``, ``rms_current_mA`` (medians) and ``n`` (seeds).
    """
    groups: dict[tuple, list[Mapping[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["participant_name"], r["label"], r["fatigue_weight"]), []).append(r)
    out = []
    for (part, label, w), rs in groups.items():
        out.append(
            {
                "participant_name": part,
                "label": label,
                "fatigue_weight": w,
                "n": len(rs),
                "ssrms_deg": float(np.median([max(r["ssrms_deg"]) for r in rs])),
                "ntt_s": float(np.median([r["ntt_s"] for r in rs])),
                "rms_current_mA": float(np.median([r["rms_current_mA"] for r in rs])),
            }
        )
    return out


def _relative_to_curve(point: Mapping[str, Any], curve: Sequence[Mapping[str, Any]]) -> tuple[str, float | None]:
    """Where a point lies against the curve: ``("above" | "below" | "outside", curve SSRMS at its NT-T)``."""
    pts = sorted(curve, key=lambda p: p["ntt_s"])
    x = [p["ntt_s"] for p in pts]
    if not pts:
        return "outside", None
    for end in (pts[0], pts[-1]):  # at an end of the curve (within 0.2 % of its NT-T): compare with that end
        if abs(point["ntt_s"] - end["ntt_s"]) <= 2e-3 * abs(end["ntt_s"]):
            return ("above" if point["ssrms_deg"] > end["ssrms_deg"] else "below"), end["ssrms_deg"]
    if not x[0] <= point["ntt_s"] <= x[-1]:
        return "outside", None
    y = float(np.exp(np.interp(point["ntt_s"], x, [math.log(max(p["ssrms_deg"], 1e-9)) for p in pts])))
    return ("above" if point["ssrms_deg"] > y else "below"), y


def comparison_summary(rows: Sequence[Mapping[str, Any]], tradeoff: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The numbers the section's findings state.

    Parameters
    ----------
    rows : sequence of mapping
        The contenders' trials (``protocol_name``, ``participant_name``, ``seed``, ``label``, ``ssrms_deg``,
        ``transient_rms_deg``).
    tradeoff : sequence of mapping
        The trade-off trials (see :func:`tradeoff_points`).

    Returns
    -------
    dict
        ``offset_worst_ssrms_deg`` (over the regulation and steps trials), ``chapter_worst_ssrms_deg`` (the
        same for the chapter's NMPC), ``transient_ratio`` (per protocol and window: median over trials of
        offset-free / chapter transient RMS), ``positions`` (per participant and point label: where it lies
        against the trade-off curve, the curve's SSRMS at its NT-T, its own SSRMS and NT-T).
    """

    def worst(label: str) -> float | None:
        v = [max(r["ssrms_deg"]) for r in rows if r["label"] == label and r["protocol_name"] in _TRACKING]
        return max(v) if v else None

    by = {(r["protocol_name"], r["participant_name"], r["seed"], r["label"]): r for r in rows}
    ratios: dict[str, list[float]] = {}
    for (proto, part, seed, label), r in by.items():
        base = by.get((proto, part, seed, "chapter NMPC"))
        if label != "offset-free NMPC" or base is None:
            continue
        for i, (a, b) in enumerate(zip(r["transient_rms_deg"], base["transient_rms_deg"])):
            ratios.setdefault(f"{proto} window {i + 1}", []).append(a / b)
    points = tradeoff_points(tradeoff)
    positions: dict[str, dict[str, Any]] = {}
    for part in dict.fromkeys(p["participant_name"] for p in points):
        curve = [p for p in points if p["participant_name"] == part and p["fatigue_weight"] is not None]
        for p in points:
            if p["participant_name"] == part and p["fatigue_weight"] is None:
                where, y = _relative_to_curve(p, curve)
                positions[f"{part} {p['label']}"] = {
                    "where": where,
                    "curve_ssrms_deg": y,
                    "ssrms_deg": p["ssrms_deg"],
                    "ntt_s": p["ntt_s"],
                }
    return {
        "offset_worst_ssrms_deg": worst("offset-free NMPC"),
        "chapter_worst_ssrms_deg": worst("chapter NMPC"),
        "transient_ratio": {k: float(np.median(v)) for k, v in ratios.items()},
        "transient_ratio_worst": {k: float(np.max(v)) for k, v in ratios.items()},
        "positions": positions,
    }


def _cell_rows(
    rows: Sequence[Mapping[str, Any]],
    labels: Sequence[str],
    metric: str,
    reduce: Callable[[Any], float],
) -> tuple[tuple[str, ...], ...]:
    """One table row per protocol and participant (in the rows' order): ``"protocol participant"``, then per
    controller in ``labels`` the median (worst) over its trials of ``reduce(row[metric])`` (trials without the
    metric left out)."""
    protos = list(dict.fromkeys(r["protocol_name"] for r in rows))
    parts = list(dict.fromkeys(r["participant_name"] for r in rows))
    out = []
    for proto in protos:
        for part in parts:
            cells = []
            for label in labels:
                vals = [
                    reduce(r[metric])
                    for r in rows
                    if r["protocol_name"] == proto
                    and r["participant_name"] == part
                    and r["label"] == label
                    and r[metric] not in (None, [])
                ]
                cells.append(_median_worst(vals))
            out.append((f"{proto} {part}", *cells))
    return tuple(out)


def _metric_tables(rows: Sequence[Mapping[str, Any]], labels: Sequence[str]) -> list[Block]:
    """The tables of the steady-state error [deg], the transient error [deg] (protocols with transient windows)
    and the RMS current [mA], one column per controller."""
    protos = list(dict.fromkeys(r["protocol_name"] for r in rows))
    head = ("protocol, participant", *labels)
    blocks: list[Block] = [
        DocTable(
            "Steady-state RMS error [deg], worst window of each trial: median (worst)",
            head,
            _cell_rows(rows, labels, "ssrms_deg", max),
        )
    ]
    with_transients = [p for p in protos if any(r["transient_rms_deg"] for r in rows if r["protocol_name"] == p)]
    if with_transients:
        t_rows = tuple(
            row
            for row in _cell_rows(rows, labels, "transient_rms_deg", lambda v: float(np.mean(v)))
            if row[0].split(" ")[0] in with_transients
        )
        blocks.append(
            DocTable(
                "Transient RMS error [deg], mean over the protocol's transient windows: median (worst)",
                head,
                t_rows,
            )
        )
    blocks.append(
        DocTable(
            "RMS stimulation current [mA]: median (worst)", head, _cell_rows(rows, labels, "rms_current_mA", float)
        )
    )
    return blocks


def _findings(s: Mapping[str, Any]) -> list[str]:
    """The section's findings, from :func:`comparison_summary`'s numbers ``s``: the offset-free NMPC against
    the target, its transients against the chapter's NMPC, where each other controller lies against the
    fatigue trade-off curve."""
    findings = []
    if s["offset_worst_ssrms_deg"] is not None:
        ok = s["offset_worst_ssrms_deg"] < _TARGET_DEG
        findings.append(
            f"Offset-free NMPC, regulation and steps: worst steady window {fmt(s['offset_worst_ssrms_deg'], 3)} deg "
            f"over all trials ({'below' if ok else 'NOT below'} the {_TARGET_DEG} deg target); the chapter's NMPC "
            f"on the same legs: {fmt(s['chapter_worst_ssrms_deg'], 3)} deg."
        )
    for k, v in s["transient_ratio"].items():
        note = (
            ""
            if k.endswith(" window 1")
            else " (a window after a reference change: the chapter's NMPC "
            "starts it from its offset, which may lie nearer the next reference)"
        )
        findings.append(
            f"Transient RMS, offset-free / chapter, {k}: median {v:.3f}, worst "
            f"{s['transient_ratio_worst'][k]:.3f}{note}."
        )
    for name, pos in s["positions"].items():
        if pos["where"] == "outside":
            findings.append(
                f"Fatigue trade-off, {name}: SSRMS {fmt(pos['ssrms_deg'], 3)} deg at NT-T "
                f"{fmt(pos['ntt_s'], 4)} s, outside the NT-T range of the fatigue-aware curve."
            )
        else:
            verdict = (
                "above the curve: the fatigue-aware NMPC reaches the same NT-T with a smaller error"
                if pos["where"] == "above"
                else "below the curve: it tracks better at that NT-T than the fatigue-aware NMPC"
            )
            findings.append(
                f"Fatigue trade-off, {name}: SSRMS {fmt(pos['ssrms_deg'], 3)} deg at NT-T "
                f"{fmt(pos['ntt_s'], 4)} s against the curve's {fmt(pos['curve_ssrms_deg'], 3)} deg there: "
                f"{verdict}."
            )
    return findings


def _tradeoff_table(points: Sequence[Mapping[str, Any]]) -> DocTable:
    """The fatigue protocol's trade-off points (:func:`tradeoff_points`), per participant the fatigue-aware
    NMPC by weight, then the others."""
    t_rows = []
    for p in sorted(
        points,
        key=lambda p: (p["participant_name"], p["fatigue_weight"] is None, p["fatigue_weight"] or 0.0, p["label"]),
    ):
        name = p["label"] if p["fatigue_weight"] is None else f"{p['label']}, weight {p['fatigue_weight']:g}"
        t_rows.append(
            (
                f"{p['participant_name']} {name}",
                fmt(p["ssrms_deg"], 3),
                fmt(p["ntt_s"], 4),
                fmt(p["rms_current_mA"], 3),
                str(p["n"]),
            )
        )
    return DocTable(
        "Fatigue protocol trade-off (medians over seeds)",
        ("controller", "SSRMS [deg]", "NT-T [s]", "RMS current [mA]", "seeds"),
        tuple(t_rows),
    )


def comparison_blocks(
    rows: Sequence[Mapping[str, Any]],
    tradeoff: Sequence[Mapping[str, Any]],
    labels: Sequence[str],
    seeds: Sequence[int],
    *,
    figures: Mapping[str, Sequence[str | Path]] | None = None,
    out_dir: Path | None = None,
) -> list[Block]:
    """The section's blocks: what was run, the tables, the findings, the figures.

    Parameters
    ----------
    rows : sequence of mapping
        The contenders' trials (``protocol_name``, ``participant_name``, ``seed``, ``label``, ``ssrms_deg``,
        ``transient_rms_deg``, ``rms_current_mA``, ``ntt_s``).
    tradeoff : sequence of mapping
        The fatigue protocol's trade-off trials (see :func:`tradeoff_points`).
    labels : sequence of str
        The controllers in column order.
    seeds : sequence of int
        The virtual participant's seeds the rows cover.
    figures : mapping of str to sequence of path, optional
        Caption to a saved figure's files.
    out_dir : Path, optional
        The report's folder (figure paths are made relative to it).
    """
    seed_text = f"{min(seeds)}–{max(seeds)}" if len(seeds) > 1 else str(seeds[0])
    blocks: list[Block] = [
        Heading(2, "Beyond the chapter: offset-free and fatigue-aware NMPC"),
        Paragraph(
            f"Every protocol, every participant, on the virtual participant (its mismatch and 30 ms delay) over "
            f"seeds {seed_text}: the chapter's NMPC, the offset-free NMPC (an EKF of a torque offset, the "
            "target recomputed every sample), the fatigue-aware NMPC (an EKF of the fitness and a torque offset, "
            "the fitness a state of the controller's model; fatigue weight 0 here) and the PID. Cells: median "
            "(worst) over participants' seeds; a trial's steady-state value is its worst window."
        ),
        *_metric_tables(rows, labels),
        Heading(3, "Findings"),
        Bullets(tuple(_findings(comparison_summary(rows, tradeoff)))),
    ]
    points = tradeoff_points(tradeoff)
    if points:
        blocks.append(_tradeoff_table(points))
    if figures:
        blocks.append(Heading(3, "Figures"))
        blocks.extend(figure_blocks(figures, out_dir or Path("."))[1:])  # its images, under this section
    return blocks
