"""The report of a set of trials: the chapter's Tables 4.1-4.3, the fatigue comparison, the computation time.

:func:`tables` computes the numbers; :func:`write_report` lays them out once as a small document (headings,
paragraphs, lists, tables, figures) and renders that document to Markdown and to standalone HTML, so both files
always show the same data.

Which results fill which cell
-----------------------------
Tables 4.1-4.3 compare, per participant, the chapter's experiment with our NMPC runs of the same protocol on
the virtual participant (``metadata["plant"] == "virtual"``, the stand-in for the chapter's experiments) and on
the exact model (``"exact"``, the chapter's simulations). Results of other controllers are not in these tables.
Where several runs (e.g. seeds) fall into one cell, ours is their mean and the table's note says so.
"""

from __future__ import annotations

import copy
import html
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence
from urllib.parse import quote

import numpy as np

from ..errors import InputError, PathNotFoundError
from ..experiments.chapter import CHAPTER
from ..results import TrialResult
from .figures import PLANT_LABELS

__all__ = ["write_report", "tables", "MISSING"]

#: Text of a cell without a number.
MISSING = "—"

#: The chapter's tables: protocol, table number, title, and per metric its name and window labels.
_WINDOW_TABLES: tuple[tuple[str, str, str, tuple[tuple[str, str, tuple[str, ...]], ...]], ...] = (
    ("regulation", "Table 4.1", "regulation at 40 deg",
     (("transient_rms_deg", "transient RMS", ("5–10 s",)), ("ssrms_deg", "SSRMS", ("10–30 s",)))),
    ("steps", "Table 4.2", "changing reference (40, 20, 60 deg)",
     (("transient_rms_deg", "transient RMS", ("5–10 s", "15–20 s", "25–30 s")),
      ("ssrms_deg", "SSRMS", ("10–15 s", "20–25 s", "30–35 s")))),
    ("disturbance", "Table 4.3", "disturbance rejection",
     (("transient_rms_deg", "transient RMS", ("5–10 s",)),
      ("ssrms_deg", "SSRMS", ("10–30 s, disturbances included",)))),
)
_PLANTS = ("virtual", "exact")
_COLUMNS = {"chapter": "chapter (experiment)", "virtual": "ours (virtual participant)", "exact": "ours (exact model)"}
_PROTOCOL_ORDER = ("regulation", "steps", "disturbance", "fatigue")
_CONTROLLER_ORDER = ("nmpc", "pid", "lqr")
_FATIGUE_ROWS = (
    ("peak_torque_Nm", "peak torque, pre-regulation test [N m]"),
    ("ssrms_deg", "SSRMS 10–60 s [deg]"),
    ("rms_current_mA", "RMS current 5–60 s [mA]"),
    ("ntt_s", "NT-T integral, post-regulation test [s]"),
)
_STEP_STATS = ("mean", "median", "p99", "max")


@dataclass(frozen=True)
class _Finding:
    """One of the chapter's qualitative fatigue findings: ``lhs`` controller's metric ``op`` the other's."""

    key: str
    text: str
    metric: str
    unit: str
    lhs: str
    op: str
    rhs: str


_FINDINGS = (
    _Finding("pid_ssrms_lower", "PID SSRMS < NMPC SSRMS (the PID keeps the angle better)", "ssrms_deg", "deg",
             "pid", "<", "nmpc"),
    _Finding("pid_current_higher", "PID RMS current > NMPC RMS current (by raising the current)", "rms_current_mA",
             "mA", "pid", ">", "nmpc"),
    _Finding("nmpc_ntt_higher", "NMPC NT-T > PID NT-T (the PID leaves the muscle more fatigued)", "ntt_s", "s",
             "nmpc", ">", "pid"),
)


# ----------------------------------------------------------------------------------------- selecting results
def _meta(result: TrialResult, key: str) -> Any:
    try:
        return result.metadata[key]
    except KeyError:
        raise InputError(f"result metadata lacks {key!r}; it has {sorted(result.metadata)}") from None


def _matching(results: Iterable[TrialResult], **want: str) -> list[TrialResult]:
    return [r for r in results if all(str(_meta(r, k)) == v for k, v in want.items())]


def _natural_key(name: str) -> list[Any]:
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def _ordered(values: Iterable[Any], preferred: Sequence[str] = ()) -> list[str]:
    """Distinct values as strings: the preferred ones in their order, then the others in natural order."""
    distinct = {str(v) for v in values}
    return [p for p in preferred if p in distinct] + sorted(distinct - set(preferred), key=_natural_key)


def _mean_lists(lists: list[list[float]], what: str) -> list[float]:
    lengths = {len(v) for v in lists}
    if len(lengths) != 1:
        raise InputError(f"runs of one table cell have {what} of different lengths: {sorted(lengths)}")
    return [float(np.mean([v[i] for v in lists])) for i in range(lengths.pop())]


def _mean_optional(values: list[float | None]) -> float | None:
    if any(v is None for v in values):
        return None
    return float(np.mean(values))


def _ours_windows(runs: list[TrialResult]) -> dict[str, Any] | None:
    if not runs:
        return None
    return {
        "transient_rms_deg": _mean_lists([list(r.metrics.transient_rms_deg) for r in runs], "transient RMS windows"),
        "ssrms_deg": _mean_lists([list(r.metrics.ssrms_deg) for r in runs], "SSRMS windows"),
        "runs": len(runs),
        "seeds": [_meta(r, "seed") for r in runs],
    }


def _ours_fatigue(runs: list[TrialResult]) -> dict[str, Any] | None:
    if not runs:
        return None
    return {
        "peak_torque_Nm": _mean_optional([r.metrics.peak_torque_Nm for r in runs]),
        "ssrms_deg": _mean_lists([list(r.metrics.ssrms_deg) for r in runs], "SSRMS windows"),
        "rms_current_mA": _mean_optional([r.metrics.rms_current_mA for r in runs]),
        "ntt_s": _mean_optional([r.metrics.ntt_s for r in runs]),
        "runs": len(runs),
        "seeds": [_meta(r, "seed") for r in runs],
    }


def _scalar(value: Any) -> float | None:
    """A metric as one finite number (the first window of a list), or None."""
    if isinstance(value, (list, tuple)):
        value = value[0] if value else None
    if value is None or not math.isfinite(float(value)):
        return None
    return float(value)


def _findings(nmpc: dict[str, Any] | None, pid: dict[str, Any] | None) -> dict[str, bool | None] | None:
    """Whether each qualitative finding holds (None: a number is missing); ``all_hold`` sums them up."""
    if nmpc is None or pid is None:
        return None
    side = {"nmpc": nmpc, "pid": pid}
    out: dict[str, bool | None] = {}
    for f in _FINDINGS:
        a, b = _scalar(side[f.lhs][f.metric]), _scalar(side[f.rhs][f.metric])
        out[f.key] = None if a is None or b is None else bool(a < b if f.op == "<" else a > b)
    verdicts = list(out.values())
    out["all_hold"] = False if False in verdicts else (None if None in verdicts else True)
    return out


def _chapter_windows(protocol: str, participant: str) -> dict[str, list[float]] | None:
    table = CHAPTER[protocol]
    found = {metric: list(by_person[participant]) for metric, by_person in table.items() if participant in by_person}
    return found or None


def _computation_time(results: list[TrialResult], timing: Mapping[str, Any] | None) -> dict[str, Any]:
    trials = []
    for r in results:
        if str(_meta(r, "controller")) != "nmpc":
            continue
        st = r.metrics.step_time_us or {}
        trials.append({
            "participant": str(_meta(r, "participant")), "protocol": str(_meta(r, "protocol")),
            "plant": str(_meta(r, "plant")), "seed": _meta(r, "seed"),
            **{k: (float(st[k]) if st.get(k) is not None else None) for k in _STEP_STATS},
        })
    if timing is not None:
        missing = [k for k in _STEP_STATS if k not in timing]
        if missing:
            raise InputError(f"`timing` must have the keys mean, median, p99, max [us]; missing {missing}, "
                             f"got {sorted(timing)}")
        summary: dict[str, float] | None = {k: float(timing[k]) for k in _STEP_STATS}
        source = str(timing.get("source", "the timing given to the report"))
    else:
        complete = [t for t in trials if all(t[k] is not None for k in _STEP_STATS)]
        if complete:
            summary = {
                "mean": float(np.mean([t["mean"] for t in complete])),
                "median": float(np.median([t["median"] for t in complete])),
                "p99": max(t["p99"] for t in complete),
                "max": max(t["max"] for t in complete),
            }
            source = f"all {len(complete)} NMPC trial(s)"
        else:
            summary, source = None, "no NMPC trial"
    return {"chapter_mean_ms": float(CHAPTER["computation_time_ms"]), "trials": trials, "summary_us": summary,
            "source": source, "from_timing": timing is not None}


def tables(results: Sequence[TrialResult], *, timing: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The numbers behind the report's tables.

    Parameters
    ----------
    results : sequence of TrialResult
        Any mix of participants, protocols, plants, controllers and seeds.
    timing : mapping, optional
        NMPC time per step with keys ``mean``, ``median``, ``p99``, ``max`` [us] (and optionally ``source``, a
        description); replaces the summary pooled from the results' ``metrics.step_time_us``.

    Returns
    -------
    dict
        ``"regulation"``, ``"steps"``, ``"disturbance"``: ``{participant: {"chapter": ..., "virtual": ...,
        "exact": ...}}`` for every participant in ``results``; ``"chapter"`` is ``{"transient_rms_deg": [...],
        "ssrms_deg": [...]}`` [deg] (None for a participant the chapter does not have); ``"virtual"`` and
        ``"exact"`` are our NMPC runs, ``{"transient_rms_deg", "ssrms_deg", "runs", "seeds"}`` (the mean over
        ``runs`` results), or None where there is none.

        ``"fatigue"``: ``{participant: {"chapter": {"nmpc": ..., "pid": ...}, "virtual": ..., "exact": ...}}`` for
        the participants with fatigue results; each plant's entry is None or ``{"nmpc", "pid", "findings"}``,
        the controllers' ``{"peak_torque_Nm" [N m], "ssrms_deg" [deg], "rms_current_mA" [mA], "ntt_s" [s],
        "runs", "seeds"}`` (or None) and ``findings`` ``{"pid_ssrms_lower", "pid_current_higher",
        "nmpc_ntt_higher", "all_hold"}``, each True, False or None (a number missing), or None without both
        controllers.

        ``"computation_time"``: ``{"chapter_mean_ms", "trials" (one dict per NMPC result with its step-time
        statistics [us]), "summary_us" (mean, median, p99, max [us], or None), "source", "from_timing"}``. Pooled
        from the trials, the summary is the mean of their means, the median of their medians, and the largest
        p99 and maximum.

    Raises
    ------
    ValueError
        If a result lacks a metadata key the tables need, or runs of one cell have different window counts.
    """
    results = list(results)
    people = _ordered((_meta(r, "participant") for r in results)) or _ordered(CHAPTER["regulation"]["ssrms_deg"])
    out: dict[str, Any] = {}
    for protocol, *_ in _WINDOW_TABLES:
        out[protocol] = {
            p: {"chapter": _chapter_windows(protocol, p),
                **{plant: _ours_windows(_matching(results, participant=p, protocol=protocol, plant=plant,
                                                  controller="nmpc")) for plant in _PLANTS}}
            for p in people
        }
    fatigue: dict[str, Any] = {}
    fatigue_results = _matching(results, protocol="fatigue")
    for p in _ordered(_meta(r, "participant") for r in fatigue_results):
        entry: dict[str, Any] = {"chapter": copy.deepcopy(CHAPTER["fatigue"])}
        for plant in _PLANTS:
            nmpc, pid = (_ours_fatigue(_matching(fatigue_results, participant=p, plant=plant, controller=c))
                         for c in ("nmpc", "pid"))
            entry[plant] = None if nmpc is None and pid is None else {"nmpc": nmpc, "pid": pid,
                                                                      "findings": _findings(nmpc, pid)}
        fatigue[p] = entry
    out["fatigue"] = fatigue
    out["computation_time"] = _computation_time(results, timing)
    return out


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


def _at(values: Sequence[float] | None, i: int) -> float | None:
    return values[i] if values is not None and i < len(values) else None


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
    caption: str
    columns: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    groups: tuple[tuple[str, int], ...] = ()  # column groups over ``columns`` (label, span), for HTML headers

    def __post_init__(self) -> None:
        if any(len(row) != len(self.columns) for row in self.rows):
            raise InputError(f"table {self.caption!r}: every row needs {len(self.columns)} cells")
        if self.groups and sum(span for _, span in self.groups) != len(self.columns):
            raise InputError(f"table {self.caption!r}: column groups must span {len(self.columns)} columns")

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


def _plant_label(plant: str) -> str:
    return PLANT_LABELS.get(plant, plant)


def _header_blocks(results: list[TrialResult]) -> list[_Block]:
    fesmpc_versions: set[str] = set()
    other_versions: dict[str, set[str]] = {}
    for r in results:
        v = r.metadata.get("versions")
        if isinstance(v, Mapping):
            for name, ver in v.items():
                if name == "fesmpc":
                    fesmpc_versions.add(str(ver))
                else:
                    other_versions.setdefault(str(name), set()).add(str(ver))
        elif v is not None:
            fesmpc_versions.add(str(v))

    def listing(key: str, order: Sequence[str] = (), show: Any = str) -> str:
        return ", ".join(show(v) for v in _ordered((_meta(r, key) for r in results), order)) or MISSING

    items = [
        f"Trials: {len(results)}",
        f"Participants: {listing('participant')}",
        f"Protocols: {listing('protocol', _PROTOCOL_ORDER)}",
        f"Plants: {listing('plant', _PLANTS, _plant_label)}",
        f"Controllers: {listing('controller', _CONTROLLER_ORDER, str.upper)}",
        f"Seeds: {listing('seed')}",
        "fesmpc version: " + (", ".join(sorted(fesmpc_versions, key=_natural_key))
                              or "not recorded in the results' metadata"),
    ]
    if other_versions:
        items.append("Other versions: " + ", ".join(
            f"{name} {', '.join(sorted(vers, key=_natural_key))}" for name, vers in sorted(other_versions.items())))
    return [
        _Heading(1, "fesmpc report: the chapter's NMPC experiments reproduced"),
        _Bullets(tuple(items)),
        _Paragraph("The chapter's numbers are its experiments (three participants in Tables 4.1–4.3, one in the "
                   "fatigue comparison). Ours are simulations: on the virtual participant (the stand-in for the "
                   "chapter's experiments) and on the exact model (the controller's own model, the chapter's "
                   f"simulations). {MISSING} marks a missing number."),
    ]


def _runs_note(cells: dict[str, dict[str, Any]]) -> list[_Block]:
    many = [f"{p}, {_plant_label(plant)}: {c[plant]['runs']} runs (seeds {', '.join(map(str, c[plant]['seeds']))})"
            for p, c in cells.items() for plant in _PLANTS
            if isinstance(c.get(plant), dict) and c[plant]["runs"] > 1]
    if not many:
        return []
    return [_Paragraph("Where several runs fill a cell, ours is their mean: " + "; ".join(many) + ".", note=True)]


def _window_table_blocks(numbers: dict[str, Any]) -> list[_Block]:
    blocks: list[_Block] = [_Heading(2, "Tables 4.1–4.3: the chapter's experiments and our NMPC runs")]
    for protocol, number, title, metrics in _WINDOW_TABLES:
        cells = numbers[protocol]
        people = list(cells)
        rows = []
        for metric, name, windows in metrics:
            for i, window in enumerate(windows):
                row = [f"{name} {window} [deg]"]
                for p in people:
                    chapter = cells[p]["chapter"] or {}
                    row.append(_fmt_chapter(_at(chapter.get(metric), i)))
                    for plant in _PLANTS:
                        ours = cells[p][plant]
                        row.append(_fmt(_at(ours[metric] if ours else None, i)))
                rows.append(tuple(row))
        columns = ("metric, window", *[_COLUMNS[k] for _ in people for k in ("chapter", *_PLANTS)])
        groups = (("", 1), *[(p, 1 + len(_PLANTS)) for p in people])
        blocks.append(_Table(f"{number}: {title}, NMPC", columns, tuple(rows), groups))
        if not any(cells[p][plant] for p in people for plant in _PLANTS):
            blocks.append(_Paragraph(f"No NMPC results of the {protocol} protocol.", note=True))
        blocks.extend(_runs_note(cells))
    return blocks


def _verdict(holds: bool | None) -> str:
    return {True: "holds", False: "does not hold", None: "cannot be checked (a number is missing)"}[holds]


def _fatigue_blocks(numbers: dict[str, Any]) -> list[_Block]:
    blocks: list[_Block] = [_Heading(2, "Fatigue: NMPC against PID (Fig. 4.5)")]
    fatigue = numbers["fatigue"]
    if not fatigue:
        return blocks + [_Paragraph("No fatigue results.", note=True)]
    blocks.append(_Paragraph("The chapter's numbers are of its single participant, shown beside each of ours. "
                             "Its qualitative findings: the PID keeps the angle better by raising the current as "
                             "fatigue sets in, and leaves the muscle more fatigued."))
    for p, entry in fatigue.items():
        chapter = entry["chapter"]
        for plant in _PLANTS:
            ours = entry[plant]
            if ours is None:
                continue
            where = f"{p}, {_plant_label(plant)}"
            rows = []
            for metric, name in _FATIGUE_ROWS:
                row = [name]
                for c in ("nmpc", "pid"):
                    row.append(_fmt(_scalar(ours[c][metric]) if ours[c] else None))
                for c in ("nmpc", "pid"):
                    row.append(_fmt_chapter(_scalar(chapter[c][metric])))
                rows.append(tuple(row))
            blocks.append(_Heading(3, where))
            blocks.append(_Table(f"Fatigue, {where}", ("metric", "NMPC (ours)", "PID (ours)", "NMPC (chapter)",
                                                        "PID (chapter)"), tuple(rows)))
            findings = ours["findings"]
            if findings is None:
                lacking = " and ".join(c.upper() for c in ("nmpc", "pid") if ours[c] is None)
                blocks.append(_Paragraph(f"The chapter's qualitative findings cannot be checked for {where}: "
                                         f"no {lacking} result."))
                continue
            items = []
            for f in _FINDINGS:
                a, b = _scalar(ours[f.lhs][f.metric]), _scalar(ours[f.rhs][f.metric])
                items.append(f"{f.text}: {_verdict(findings[f.key])} ({f.lhs.upper()} {_fmt(a)} {f.unit}, "
                             f"{f.rhs.upper()} {_fmt(b)} {f.unit})")
            blocks.append(_Bullets(tuple(items)))
            verdicts = [findings[f.key] for f in _FINDINGS]
            held = f"{verdicts.count(True)} of {len(verdicts)} hold"
            if findings["all_hold"] is True:
                line = f"The chapter's qualitative findings hold for {where}: {held}."
            elif findings["all_hold"] is False:
                line = f"The chapter's qualitative findings do not hold for {where}: {held}."
            else:
                line = (f"The chapter's qualitative findings cannot all be checked for {where}: {held}, "
                        f"{verdicts.count(None)} cannot be checked.")
            blocks.append(_Paragraph(line))
    return blocks


def _timing_blocks(numbers: dict[str, Any]) -> list[_Block]:
    ct = numbers["computation_time"]

    def ms(us: float | None) -> float | None:
        return None if us is None else us / 1000.0

    rows = [
        (f"{t['participant']}, {t['protocol']}, {_plant_label(t['plant'])}, seed {t['seed']}",
         *[_fmt(ms(t[k])) for k in _STEP_STATS])
        for t in ct["trials"]
    ]
    summary = ct["summary_us"]
    rows.append((f"ours: {ct['source']}", *[_fmt(ms(summary[k]) if summary else None) for k in _STEP_STATS]))
    rows.append(("chapter (average)", _fmt_chapter(ct["chapter_mean_ms"], digits=2), MISSING, MISSING, MISSING))
    blocks: list[_Block] = [
        _Heading(2, "Computation time"),
        _Table("NMPC time per controller step", ("trial", "mean [ms]", "median [ms]", "p99 [ms]", "max [ms]"),
               tuple(rows)),
    ]
    if summary is not None and not ct["from_timing"]:
        blocks.append(_Paragraph("Pooled over the trials: the mean of their means, the median of their medians, "
                                 "the largest 99th percentile and the largest maximum.", note=True))
    if summary is not None:
        ratio = summary["mean"] / 1000.0 / ct["chapter_mean_ms"]
        blocks.append(_Paragraph(f"Our mean time per step is {_fmt(ms(summary['mean']))} ms against the "
                                 f"chapter's {_fmt_chapter(ct['chapter_mean_ms'], digits=2)} ms average "
                                 f"(ours / chapter = {_fmt(ratio)})."))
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
        The trials (see :func:`tables` for which fill which table).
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
    numbers = tables(results, timing=timing)
    blocks = [
        *_header_blocks(results),
        *_window_table_blocks(numbers),
        *_fatigue_blocks(numbers),
        *_timing_blocks(numbers),
        *_figure_blocks(figures or {}, out),
    ]
    title = blocks[0].text if isinstance(blocks[0], _Heading) else "fesmpc report"
    md_path, html_path = out / "report.md", out / "report.html"
    md_path.write_text(_render_markdown(blocks), encoding="utf-8", newline="\n")
    html_path.write_text(_render_html(blocks, title), encoding="utf-8", newline="\n")
    return md_path, html_path
