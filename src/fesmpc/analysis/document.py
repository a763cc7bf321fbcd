"""A small document model for reports: headings, paragraphs, lists, tables and figures, laid out once and
rendered to Markdown and to standalone HTML (inline CSS, no external assets), so both files show the same
content. Used by the chapter's report and the identification report.
"""

from __future__ import annotations

import html
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

from ..errors import PathNotFoundError

__all__ = [
    "Heading",
    "Paragraph",
    "Bullets",
    "DocTable",
    "Images",
    "Block",
    "fmt",
    "fmt_g",
    "figure_url",
    "figure_blocks",
    "render_markdown",
    "render_html",
    "write_document",
    "MISSING",
]

#: Text of a cell without a number.
MISSING = "—"


# ----------------------------------------------------------------------------------------- number formats
def _decimals(v: float, digits: int) -> int:
    if v == 0:
        return digits - 1
    return max(digits - 1 - math.floor(math.log10(abs(v))), 0)


def fmt(value: float | None, digits: int = 3) -> str:
    """``value`` to ``digits`` significant figures; None as :data:`MISSING`.

    Parameters
    ----------
    value : float or None
        The number.
    digits : int
        Significant figures.
    """
    if value is None:
        return MISSING
    v = float(value)
    if math.isnan(v):
        return "NaN"
    if math.isinf(v):
        return "∞" if v > 0 else "−∞"
    return f"{v:.{_decimals(v, digits)}f}"


def fmt_g(value: float | None, digits: int = 3) -> str:
    """``value`` in ``%g`` style with ``digits`` significant figures; None, NaN and infinities as
    :data:`MISSING`.

    Parameters
    ----------
    value : float or None
        The number.
    digits : int
        Significant figures.
    """
    if value is None or not math.isfinite(value):
        return MISSING
    return f"{value:.{digits}g}"


# ----------------------------------------------------------------------------------------- the document
@dataclass(frozen=True)
class Heading:
    """A heading.

    Attributes
    ----------
    level : int
        1 (title) to 6.
    text : str
        Its text.
    """

    level: int
    text: str


@dataclass(frozen=True)
class Paragraph:
    """A paragraph.

    Attributes
    ----------
    text : str
        Plain text (escaped when rendered).
    note : bool
        Set in italics as a note.
    """

    text: str
    note: bool = False


@dataclass(frozen=True)
class Bullets:
    """A bulleted list.

    Attributes
    ----------
    items : tuple of str
        The items, plain text.
    """

    items: tuple[str, ...]


@dataclass(frozen=True)
class DocTable:
    """A table as text: each row's label, then its printed cells.

    Attributes
    ----------
    caption : str
        Caption above the table.
    columns : tuple of str
        Column names (the first is the row labels').
    rows : tuple of tuple of str
        The rows.
    groups : tuple of (str, int)
        Column groups over ``columns`` (label, span), for HTML headers.
    """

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
class Images:
    """A figure: embedded images and links to its other files.

    Attributes
    ----------
    caption : str
        Caption.
    images : tuple of str
        URLs of the PNGs, relative to the document.
    links : tuple of (str, str)
        ``(name, URL)`` of the figure's other files (e.g. SVG).
    """

    caption: str
    images: tuple[str, ...]  # URLs relative to the report (PNGs, embedded)
    links: tuple[tuple[str, str], ...]  # (name, URL) of the other files (e.g. SVG), linked


Block = Heading | Paragraph | Bullets | DocTable | Images


def figure_url(path: str | Path, out_dir: Path) -> str:
    """URL of a saved figure relative to the report folder.

    Parameters
    ----------
    path : str or Path
        The figure's file.
    out_dir : Path
        The report's folder.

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


def figure_blocks(figures: Mapping[str, Sequence[str | Path]], out_dir: Path) -> list[Block]:
    """A "Figures" section: one :class:`Images` per figure, PNGs embedded and other files linked.

    Parameters
    ----------
    figures : mapping of str to sequence of path
        Caption to the files of one saved figure.
    out_dir : Path
        The report's folder (URLs are relative to it).
    """
    if not figures:
        return []
    blocks: list[Block] = [Heading(2, "Figures")]
    for caption, paths in figures.items():
        images, links = [], []
        for path in paths:
            url = figure_url(path, out_dir)
            if Path(path).suffix.lower() == ".png":
                images.append(url)
            else:
                links.append((Path(path).name, url))
        blocks.append(Images(str(caption), tuple(images), tuple(links)))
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


def render_markdown(blocks: Sequence[Block]) -> str:
    """The document as Markdown.

    Parameters
    ----------
    blocks : sequence of Block
        The document.
    """
    out: list[str] = []
    for b in blocks:
        if isinstance(b, Heading):
            out.append(f"{'#' * b.level} {_md_text(b.text)}")
        elif isinstance(b, Paragraph):
            out.append(f"*{_md_text(b.text)}*" if b.note else _md_text(b.text))
        elif isinstance(b, Bullets):
            out.append("\n".join(f"- {_md_text(item)}" for item in b.items))
        elif isinstance(b, DocTable):
            lines = [f"**{_md_text(b.caption)}**", ""]
            lines.append("| " + " | ".join(_md_text(c) for c in b.flat_columns()) + " |")
            lines.append("|" + "|".join([":---"] + ["---:"] * (len(b.columns) - 1)) + "|")
            lines.extend("| " + " | ".join(_md_text(c) for c in row) + " |" for row in b.rows)
            out.append("\n".join(lines))
        elif isinstance(b, Images):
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


def _render_html_table(b: DocTable) -> str:
    parts = ["<table>", f"<caption>{_h(b.caption)}</caption>", "<thead>"]
    if b.groups:
        parts.append(
            "<tr>"
            + "".join(f'<th colspan="{span}">{_h(g)}</th>' if span > 1 else f"<th>{_h(g)}</th>" for g, span in b.groups)
            + "</tr>"
        )
    parts.append("<tr>" + "".join(f'<th scope="col">{_h(c)}</th>' for c in b.columns) + "</tr>")
    parts.append("</thead>")
    parts.append("<tbody>")
    for row in b.rows:
        parts.append(f'<tr><th scope="row">{_h(row[0])}</th>' + "".join(f"<td>{_h(c)}</td>" for c in row[1:]) + "</tr>")
    parts.append("</tbody>")
    parts.append("</table>")
    return "\n".join(parts)


def render_html(blocks: Sequence[Block], title: str) -> str:
    """The document as standalone HTML.

    Parameters
    ----------
    blocks : sequence of Block
        The document.
    title : str
        The page's title.
    """
    body: list[str] = []
    for b in blocks:
        if isinstance(b, Heading):
            body.append(f"<h{b.level}>{_h(b.text)}</h{b.level}>")
        elif isinstance(b, Paragraph):
            body.append(f'<p class="note">{_h(b.text)}</p>' if b.note else f"<p>{_h(b.text)}</p>")
        elif isinstance(b, Bullets):
            body.append("<ul>\n" + "\n".join(f"<li>{_h(item)}</li>" for item in b.items) + "\n</ul>")
        elif isinstance(b, DocTable):
            body.append(_render_html_table(b))
        elif isinstance(b, Images):
            imgs = "\n".join(f'<img src="{_h(url)}" alt="{_h(b.caption)}">' for url in b.images)
            links = ""
            if b.links:
                links = " (also: " + ", ".join(f'<a href="{_h(url)}">{_h(name)}</a>' for name, url in b.links) + ")"
            body.append(f"<figure>\n{imgs}\n<figcaption>{_h(b.caption)}{links}</figcaption>\n</figure>")
        else:  # pragma: no cover - every block type is handled above
            raise TypeError(f"unknown report block {type(b).__name__}")
    return (
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        f"<title>{_h(title)}</title>\n<style>\n{_CSS}\n</style>\n</head>\n<body>\n"
        + "\n".join(body)
        + "\n</body>\n</html>\n"
    )


def write_document(out_dir: str | Path, blocks: Sequence[Block], stem: str = "report") -> tuple[Path, Path]:
    """Write ``blocks`` as ``<stem>.md`` and ``<stem>.html`` in ``out_dir`` (created if missing).

    Parameters
    ----------
    out_dir : str or Path
        Folder.
    blocks : sequence of Block
        The document; the first heading is the HTML title.
    stem : str
        File name without suffix.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    title = next((b.text for b in blocks if isinstance(b, Heading)), "fesmpc report")
    md_path, html_path = out / f"{stem}.md", out / f"{stem}.html"
    md_path.write_text(render_markdown(blocks), encoding="utf-8", newline="\n")
    html_path.write_text(render_html(blocks, title), encoding="utf-8", newline="\n")
    return md_path, html_path
