"""The report of a set of trials as ``report.md`` and ``report.html``: the chapter's Tables 4.1-4.3, the fatigue
comparison, the computation time.

:func:`~fesmpc.analysis.sections.report_data` decides which numbers fill which cell (see
:mod:`fesmpc.analysis.tables`); this module prints them: :func:`write_report` lays them out once as a small
document (headings, paragraphs, lists, tables, figures) and renders that document to Markdown and to standalone
HTML, so both files always show the same data.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ..results import TrialResult
from .document import (
    MISSING,
    Block as _Block,
    Bullets as _Bullets,
    DocTable as _Table,
    Heading as _Heading,
    Paragraph as _Paragraph,
    _decimals,
    figure_blocks as _figure_blocks,
    fmt as _fmt,
    render_html as _render_html,
    render_markdown as _render_markdown,
)
from .sections import Cell, FatigueSection, Overview, ReportData, Table, TimingSection, WindowSection, report_data

__all__ = ["write_report", "MISSING", "CALIBRATION_NOTE"]


#: What the virtual participant's column is: calibrated to the chapter's offsets, not a prediction of them.
CALIBRATION_NOTE = (
    "The virtual participant's 3 % static parameter spread was chosen so that its steady-state "
    "offsets are of the chapter's order: that column is calibrated to the chapter, not predicted."
)


# ----------------------------------------------------------------------------------------- number formats
def _fmt_chapter(value: float | None, digits: int = 3) -> str:
    """The chapter's number as printed: ``digits`` significant figures, more where the chapter gave more."""
    if value is None:
        return MISSING
    v = float(value)
    text = repr(v)
    given = len(text.split(".")[1]) if "." in text and "e" not in text else 0
    return f"{v:.{max(_decimals(v, digits), given)}f}"


def _cell(cell: Cell) -> str:
    """A table cell as printed: the chapter's number as the chapter gave it, ours to its precision."""
    return (_fmt_chapter if cell.chapter else _fmt)(cell.value, cell.digits)


def _table_block(t: Table) -> _Table:
    return _Table(t.caption, t.columns, tuple((row.label, *map(_cell, row.cells)) for row in t.rows), t.groups)


def _header_blocks(o: Overview) -> list[_Block]:
    def listing(values: Sequence[str]) -> str:
        return ", ".join(values) or MISSING

    items = [
        f"Trials: {o.trials}",
        f"Participants: {listing(o.participants)}",
        f"Protocols: {listing(o.protocols)}",
        f"Plants: {listing(o.plants)}",
        f"Controllers: {listing(o.controllers)}",
        f"Seeds: {listing(o.seeds)}",
        "fesmpc version: " + (", ".join(o.fesmpc_versions) or "not recorded in the results' metadata"),
    ]
    if o.other_versions:
        items.append("Other versions: " + ", ".join(f"{name} {', '.join(vers)}" for name, vers in o.other_versions))
    return [
        _Heading(1, "fesmpc report: the chapter's NMPC experiments reproduced"),
        _Bullets(tuple(items)),
        _Paragraph(
            "The chapter's numbers are its experiments (three participants in Tables 4.1–4.3, one in the "
            "fatigue comparison). Ours are simulations: on the virtual participant (the stand-in for the "
            "chapter's experiments) and on the exact model (the controller's own model, the chapter's "
            f"simulations). {MISSING} marks a missing number."
        ),
        _Paragraph(CALIBRATION_NOTE),
    ]


def _window_table_blocks(sections: Sequence[WindowSection]) -> list[_Block]:
    blocks: list[_Block] = [_Heading(2, "Tables 4.1–4.3: the chapter's experiments and our NMPC runs")]
    for sec in sections:
        blocks.append(_table_block(sec.table))
        if not sec.has_results:
            blocks.append(_Paragraph(f"No NMPC results of the {sec.protocol} protocol.", note=True))
        if sec.pooled:
            many = "; ".join(f"{c.where}: {c.runs} runs (seeds {', '.join(map(str, c.seeds))})" for c in sec.pooled)
            blocks.append(_Paragraph(f"Where several runs fill a cell, ours is their mean: {many}.", note=True))
    return blocks


def _verdict(holds: bool | None) -> str:
    return {True: "holds", False: "does not hold", None: "cannot be checked (a number is missing)"}[holds]


def _findings_blocks(sec: FatigueSection) -> list[_Block]:
    if sec.checks is None:
        return [
            _Paragraph(
                f"The chapter's qualitative findings cannot be checked for {sec.where}: "
                f"no {' and '.join(sec.lacking)} result."
            )
        ]
    items = tuple(
        f"{c.text}: {_verdict(c.holds)} ({c.lhs} {_fmt(c.lhs_value)} {c.unit}, {c.rhs} {_fmt(c.rhs_value)} {c.unit})"
        for c in sec.checks
    )
    verdicts = [c.holds for c in sec.checks]
    held = f"{verdicts.count(True)} of {len(verdicts)} hold"
    if sec.all_hold is True:
        line = f"The chapter's qualitative findings hold for {sec.where}: {held}."
    elif sec.all_hold is False:
        line = f"The chapter's qualitative findings do not hold for {sec.where}: {held}."
    else:
        line = (
            f"The chapter's qualitative findings cannot all be checked for {sec.where}: {held}, "
            f"{verdicts.count(None)} cannot be checked."
        )
    return [_Bullets(items), _Paragraph(line)]


def _fatigue_blocks(sections: Sequence[FatigueSection]) -> list[_Block]:
    blocks: list[_Block] = [_Heading(2, "Fatigue: NMPC against PID (Fig. 4.5)")]
    if not sections:
        return blocks + [_Paragraph("No fatigue results.", note=True)]
    blocks.append(
        _Paragraph(
            "The chapter's numbers are of its single participant, shown beside each of ours. "
            "Its qualitative findings: the PID keeps the angle better by raising the current as "
            "fatigue sets in, and leaves the muscle more fatigued."
        )
    )
    for sec in sections:
        blocks += [_Heading(3, sec.where), _table_block(sec.table), *_findings_blocks(sec)]
    return blocks


def _timing_blocks(sec: TimingSection) -> list[_Block]:
    blocks: list[_Block] = [_Heading(2, "Computation time"), _table_block(sec.table)]
    if sec.pooled:
        blocks.append(
            _Paragraph(
                "Pooled over the trials: the mean of their means, the median of their medians, "
                "the largest 99th percentile and the largest maximum.",
                note=True,
            )
        )
    if sec.mean_ms is not None:
        blocks.append(
            _Paragraph(
                f"Our mean time per step is {_fmt(sec.mean_ms)} ms against the "
                f"chapter's {_fmt_chapter(sec.chapter_mean_ms, digits=2)} ms average "
                f"(ours / chapter = {_fmt(sec.ratio)})."
            )
        )
    else:
        blocks.append(_Paragraph("No NMPC time per step was recorded.", note=True))
    return blocks


def write_report(
    out_dir: str | Path,
    results: Sequence[TrialResult],
    *,
    timing: Mapping[str, Any] | None = None,
    figures: Mapping[str, Sequence[str | Path]] | None = None,
    extra: Sequence[_Block] = (),
) -> tuple[Path, Path]:
    """Write ``report.md`` and ``report.html`` comparing the results with the chapter.

    Parameters
    ----------
    out_dir : str or Path
        Folder of the report (created if missing; existing report files in it are replaced).
    results : sequence of TrialResult
        The trials (see :func:`~fesmpc.analysis.tables.tables` for which fill which table).
    timing : mapping, optional
        NMPC time per step with keys ``mean``, ``median``, ``p99``, ``max`` [us] (optionally ``source``);
        default: pooled from the NMPC results' ``metrics.step_time_us``.
    figures : mapping of str to sequence of path, optional
        Caption to the files of one saved figure (e.g. from :func:`~fesmpc.analysis.save_figure`). PNGs are
        embedded, other files (SVG) linked, all by paths relative to ``out_dir``. A relative path is read as
        relative to ``out_dir`` where the file is there, else to the working directory.
    extra : sequence of Block
        Sections after the chapter's (e.g. :func:`~fesmpc.analysis.comparison.comparison_blocks`).

    Returns
    -------
    tuple of Path
        ``(report.md, report.html)``. The HTML is standalone (inline CSS, no external assets); both files
        hold the same document and no timestamp, so the same input gives the same bytes.

    Raises
    ------
    ValueError
        If a result lacks a metadata key the report needs, or ``timing`` lacks a statistic.
    FileNotFoundError
        If a figure file does not exist.
    """
    results = list(results)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data: ReportData = report_data(results, timing=timing)
    blocks = [
        *_header_blocks(data.overview),
        *_window_table_blocks(data.windows),
        *_fatigue_blocks(data.fatigue),
        *_timing_blocks(data.timing),
        *_figure_blocks(figures or {}, out),
        *extra,
    ]
    title = blocks[0].text if isinstance(blocks[0], _Heading) else "fesmpc report"
    md_path, html_path = out / "report.md", out / "report.html"
    md_path.write_text(_render_markdown(blocks), encoding="utf-8", newline="\n")
    html_path.write_text(_render_html(blocks, title), encoding="utf-8", newline="\n")
    return md_path, html_path
