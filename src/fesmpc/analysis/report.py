"""The report of a set of trials as ``report.md`` and ``report.html``: the chapter's Tables 4.1-4.3, the fatigue
comparison, the computation time.

:func:`~fesmpc.analysis.sections.report_data` decides which numbers fill which cell (see
:mod:`fesmpc.analysis.tables`); this module prints them: :func:`write_report` lays them out once as a small
document (headings, paragraphs, lists, tables, figures) and renders that document to Markdown and to standalone
HTML, so both files always show the same data.
"""

from __future__ import annotations

import html
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence
from urllib.parse import quote

from ..errors import PathNotFoundError
from ..results import TrialResult
from .sections import Cell, FatigueSection, Overview, ReportData, Table, TimingSection, WindowSection, report_data

__all__ = ["write_report", "MISSING", "CALIBRATION_NOTE"]

#: Text of a cell without a number.
MISSING = "—"

#: What the virtual participant's column is: calibrated to the chapter's offsets, not a prediction of them.
CALIBRATION_NOTE = ("The virtual participant's 3 % static parameter spread was chosen so that its steady-state "
                    "offsets are of the chapter's order: that column is calibrated to the chapter, not predicted.")


# ----------------------------------------------------------------------------------------- number formats
def _decimals(v: float, digits: int) -> int:
    if v == 0:
        return digits - 1
    return max(digits - 1 - math.floor(math.log10(abs(v))), 0)


def _fmt(value: float | None, digits: int = 3) -> str:
    """Ours: ``digits`` significant figures (the chapter's precision); None as :data:`MISSING`."""
    if value is None:
        return MISSING
    v = float(value)
    if math.isnan(v):
        return "NaN"
    if math.isinf(v):
        return "∞" if v > 0 else "−∞"
    return f"{v:.{_decimals(v, digits)}f}"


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


# ----------------------------------------------------------------------------------------- the document
@dataclass(frozen=True)
class _Heading:
    level: int
    text: str


@dataclass(frozen=True)
class _Paragraph:
    text: str
    note: bool = False


@dataclass(frozen=True)
class _Bullets:
    items: tuple[str, ...]


@dataclass(frozen=True)
class _Table:
    """A :class:`~fesmpc.analysis.sections.Table` as text: the row label, then the printed cells."""

    caption: str
    columns: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    groups: tuple[tuple[str, int], ...] = ()  # column groups over ``columns`` (label, span), for HTML headers

    def flat_columns(self) -> list[str]:
        """Column names with their group prefixed (for formats without grouped headers)."""
        if not self.groups:
            return list(self.columns)
        prefixes = [g for g, span in self.groups for _ in range(span)]
        return [f"{g}: {c}" if g else c for g, c in zip(prefixes, self.columns)]


@dataclass(frozen=True)
class _Images:
    caption: str
    images: tuple[str, ...]  # URLs relative to the report (PNGs, embedded)
    links: tuple[tuple[str, str], ...]  # (name, URL) of the other files (e.g. SVG), linked


_Block = _Heading | _Paragraph | _Bullets | _Table | _Images


def _figure_url(path: str | Path, out_dir: Path) -> str:
    """URL of a saved figure relative to the report folder.

    A relative ``path`` is taken relative to ``out_dir`` where that file exists, else relative to the working
    directory.
    """
    p = Path(path)
    if not p.is_absolute():
        if (out_dir / p).exists():
            return quote(p.as_posix())
        if not p.exists():
            raise PathNotFoundError(f"figure {str(path)!r} not found (looked in {out_dir} and {Path.cwd()})")
        p = p.resolve()
    elif not p.exists():
        raise PathNotFoundError(f"figure {str(path)!r} not found")
    try:
        rel = os.path.relpath(p, out_dir.resolve())
    except ValueError:  # another drive (Windows): no relative path exists
        return p.as_uri()
    return quote(Path(rel).as_posix())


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
        _Paragraph("The chapter's numbers are its experiments (three participants in Tables 4.1–4.3, one in the "
                   "fatigue comparison). Ours are simulations: on the virtual participant (the stand-in for the "
                   "chapter's experiments) and on the exact model (the controller's own model, the chapter's "
                   f"simulations). {MISSING} marks a missing number."),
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
        return [_Paragraph(f"The chapter's qualitative findings cannot be checked for {sec.where}: "
                           f"no {' and '.join(sec.lacking)} result.")]
    items = tuple(f"{c.text}: {_verdict(c.holds)} ({c.lhs} {_fmt(c.lhs_value)} {c.unit}, "
                  f"{c.rhs} {_fmt(c.rhs_value)} {c.unit})" for c in sec.checks)
    verdicts = [c.holds for c in sec.checks]
    held = f"{verdicts.count(True)} of {len(verdicts)} hold"
    if sec.all_hold is True:
        line = f"The chapter's qualitative findings hold for {sec.where}: {held}."
    elif sec.all_hold is False:
        line = f"The chapter's qualitative findings do not hold for {sec.where}: {held}."
    else:
        line = (f"The chapter's qualitative findings cannot all be checked for {sec.where}: {held}, "
                f"{verdicts.count(None)} cannot be checked.")
    return [_Bullets(items), _Paragraph(line)]


def _fatigue_blocks(sections: Sequence[FatigueSection]) -> list[_Block]:
    blocks: list[_Block] = [_Heading(2, "Fatigue: NMPC against PID (Fig. 4.5)")]
    if not sections:
        return blocks + [_Paragraph("No fatigue results.", note=True)]
    blocks.append(_Paragraph("The chapter's numbers are of its single participant, shown beside each of ours. "
                             "Its qualitative findings: the PID keeps the angle better by raising the current as "
                             "fatigue sets in, and leaves the muscle more fatigued."))
    for sec in sections:
        blocks += [_Heading(3, sec.where), _table_block(sec.table), *_findings_blocks(sec)]
    return blocks


def _timing_blocks(sec: TimingSection) -> list[_Block]:
    blocks: list[_Block] = [_Heading(2, "Computation time"), _table_block(sec.table)]
    if sec.pooled:
        blocks.append(_Paragraph("Pooled over the trials: the mean of their means, the median of their medians, "
                                 "the largest 99th percentile and the largest maximum.", note=True))
    if sec.mean_ms is not None:
        blocks.append(_Paragraph(f"Our mean time per step is {_fmt(sec.mean_ms)} ms against the "
                                 f"chapter's {_fmt_chapter(sec.chapter_mean_ms, digits=2)} ms average "
                                 f"(ours / chapter = {_fmt(sec.ratio)})."))
    else:
        blocks.append(_Paragraph("No NMPC time per step was recorded.", note=True))
    return blocks


def _figure_blocks(figures: Mapping[str, Sequence[str | Path]], out_dir: Path) -> list[_Block]:
    if not figures:
        return []
    blocks: list[_Block] = [_Heading(2, "Figures")]
    for caption, paths in figures.items():
        images, links = [], []
        for path in paths:
            url = _figure_url(path, out_dir)
            if Path(path).suffix.lower() == ".png":
                images.append(url)
            else:
                links.append((Path(path).name, url))
        blocks.append(_Images(str(caption), tuple(images), tuple(links)))
    return blocks


# ----------------------------------------------------------------------------------------- rendering
#: Characters that can change how Markdown reads plain text: always special, or special where they open an
#: HTML tag or entity, or at the start of a line (heading, block quote).
_MD_SPECIAL = re.compile(r"[\\`*_|~]|<(?=[A-Za-z/!?])|&(?=[A-Za-z#])|^[#>]")


def _md_text(text: str) -> str:
    """Plain text as Markdown, backslash-escaping what would otherwise be markup (brackets only where they
    could form a link)."""
    text = " ".join(str(text).split("\n"))
    text = _MD_SPECIAL.sub(lambda m: "\\" + m.group(0), text)
    if "](" in text or "][" in text or "]:" in text:
        text = text.replace("[", r"\[").replace("]", r"\]")
    return text


def _render_markdown(blocks: Sequence[_Block]) -> str:
    out: list[str] = []
    for b in blocks:
        if isinstance(b, _Heading):
            out.append(f"{'#' * b.level} {_md_text(b.text)}")
        elif isinstance(b, _Paragraph):
            out.append(f"*{_md_text(b.text)}*" if b.note else _md_text(b.text))
        elif isinstance(b, _Bullets):
            out.append("\n".join(f"- {_md_text(item)}" for item in b.items))
        elif isinstance(b, _Table):
            lines = [f"**{_md_text(b.caption)}**", ""]
            lines.append("| " + " | ".join(_md_text(c) for c in b.flat_columns()) + " |")
            lines.append("|" + "|".join([":---"] + ["---:"] * (len(b.columns) - 1)) + "|")
            lines.extend("| " + " | ".join(_md_text(c) for c in row) + " |" for row in b.rows)
            out.append("\n".join(lines))
        elif isinstance(b, _Images):
            lines = [f"![{_md_text(b.caption)}]({url})" for url in b.images]
            text = f"*{_md_text(b.caption)}*"
            if b.links:
                text += " (also: " + ", ".join(f"[{_md_text(name)}]({url})" for name, url in b.links) + ")"
            out.append("\n\n".join([*lines, text]))
        else:  # pragma: no cover - every block type is handled above
            raise TypeError(f"unknown report block {type(b).__name__}")
    return "\n\n".join(out) + "\n"


_CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; max-width: 72em; margin: 2em auto;
       padding: 0 1em; color: #222; line-height: 1.45; }
h1 { font-size: 1.6em; } h2 { margin-top: 2em; border-bottom: 1px solid #ddd; } h3 { margin-top: 1.5em; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.92em; }
caption { caption-side: top; text-align: left; font-weight: bold; padding: 0.3em 0; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; }
thead th { background: #f0f0f0; text-align: center; }
tbody th { text-align: left; font-weight: normal; }
td { text-align: right; font-variant-numeric: tabular-nums; }
p.note { color: #555; font-size: 0.9em; font-style: italic; }
figure { margin: 1.5em 0; } figure img { max-width: 100%; height: auto; display: block; }
figcaption { font-style: italic; color: #444; }
""".strip()


def _h(text: Any) -> str:
    return html.escape(str(text), quote=True)


def _render_html_table(b: _Table) -> str:
    parts = ["<table>", f"<caption>{_h(b.caption)}</caption>", "<thead>"]
    if b.groups:
        parts.append("<tr>" + "".join(f'<th colspan="{span}">{_h(g)}</th>' if span > 1 else f"<th>{_h(g)}</th>"
                                      for g, span in b.groups) + "</tr>")
    parts.append("<tr>" + "".join(f'<th scope="col">{_h(c)}</th>' for c in b.columns) + "</tr>")
    parts.append("</thead>")
    parts.append("<tbody>")
    for row in b.rows:
        parts.append(f'<tr><th scope="row">{_h(row[0])}</th>' + "".join(f"<td>{_h(c)}</td>" for c in row[1:])
                     + "</tr>")
    parts.append("</tbody>")
    parts.append("</table>")
    return "\n".join(parts)


def _render_html(blocks: Sequence[_Block], title: str) -> str:
    body: list[str] = []
    for b in blocks:
        if isinstance(b, _Heading):
            body.append(f"<h{b.level}>{_h(b.text)}</h{b.level}>")
        elif isinstance(b, _Paragraph):
            body.append(f'<p class="note">{_h(b.text)}</p>' if b.note else f"<p>{_h(b.text)}</p>")
        elif isinstance(b, _Bullets):
            body.append("<ul>\n" + "\n".join(f"<li>{_h(item)}</li>" for item in b.items) + "\n</ul>")
        elif isinstance(b, _Table):
            body.append(_render_html_table(b))
        elif isinstance(b, _Images):
            imgs = "\n".join(f'<img src="{_h(url)}" alt="{_h(b.caption)}">' for url in b.images)
            links = ""
            if b.links:
                links = " (also: " + ", ".join(f'<a href="{_h(url)}">{_h(name)}</a>' for name, url in b.links) + ")"
            body.append(f"<figure>\n{imgs}\n<figcaption>{_h(b.caption)}{links}</figcaption>\n</figure>")
        else:  # pragma: no cover - every block type is handled above
            raise TypeError(f"unknown report block {type(b).__name__}")
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<title>{_h(title)}</title>\n<style>\n{_CSS}\n</style>\n</head>\n<body>\n"
            + "\n".join(body) + "\n</body>\n</html>\n")


def write_report(out_dir: str | Path, results: Sequence[TrialResult], *, timing: Mapping[str, Any] | None = None,
                 figures: Mapping[str, Sequence[str | Path]] | None = None) -> tuple[Path, Path]:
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
    ]
    title = blocks[0].text if isinstance(blocks[0], _Heading) else "fesmpc report"
    md_path, html_path = out / "report.md", out / "report.html"
    md_path.write_text(_render_markdown(blocks), encoding="utf-8", newline="\n")
    html_path.write_text(_render_html(blocks, title), encoding="utf-8", newline="\n")
    return md_path, html_path
