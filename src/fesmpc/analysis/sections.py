"""The report's sections as plain data: its tables (:class:`Table`: row labels and :class:`Cell` numbers), the
fatigue findings and the timing summary, laid out from the numbers of :func:`fesmpc.analysis.tables.tables`;
:mod:`fesmpc.analysis.report` prints them as Markdown and HTML.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from ..errors import InputError
from ..results import TrialResult
from .tables import (
    _COLUMNS,
    _CONTROLLER_ORDER,
    _FATIGUE_ROWS,
    _FINDINGS,
    _PROTOCOL_ORDER,
    _WINDOW_TABLES,
    PLANTS,
    STEP_STATS,
    _meta,
    _natural_key,
    _ordered,
    _plant_label,
    _scalar,
    tables,
)

__all__ = [
    "report_data",
    "Cell",
    "Row",
    "Table",
    "Overview",
    "Pooled",
    "WindowSection",
    "FindingCheck",
    "FatigueSection",
    "TimingSection",
    "ReportData",
]


# ----------------------------------------------------------------------------------------- the tables' layout
@dataclass(frozen=True)
class Cell:
    """One number of a table.

    Attributes
    ----------
    value : float or None
        The number in the unit of its row or column (None: missing).
    chapter : bool
        Whether it is the chapter's published number (printed as the chapter gave it) rather than ours.
    digits : int
        Significant figures to print (the chapter's precision, 3; 2 for its computation time).
    """

    value: float | None
    chapter: bool = False
    digits: int = 3


@dataclass(frozen=True)
class Row:
    """One row of a table.

    Attributes
    ----------
    label : str
        The row's label (its metric, window and unit), the first column.
    cells : tuple of Cell
        The numbers of the other columns, in their order.
    """

    label: str
    cells: tuple[Cell, ...]


@dataclass(frozen=True)
class Table:
    """A table of the report.

    Attributes
    ----------
    caption : str
        The table's caption.
    columns : tuple of str
        Every column's header, the row labels' first.
    rows : tuple of Row
        The rows, each with one cell per column after the first.
    groups : tuple of (str, int)
        Column groups over ``columns`` (label, number of columns spanned), e.g. one per participant, or none.
        A row that does not fill every column, or groups that do not span them, are a ValueError.
    """

    caption: str
    columns: tuple[str, ...]
    rows: tuple[Row, ...]
    groups: tuple[tuple[str, int], ...] = ()

    def __post_init__(self) -> None:
        if any(len(row.cells) + 1 != len(self.columns) for row in self.rows):
            raise InputError(f"table {self.caption!r}: every row needs {len(self.columns)} cells")
        if self.groups and sum(span for _, span in self.groups) != len(self.columns):
            raise InputError(f"table {self.caption!r}: column groups must span {len(self.columns)} columns")


@dataclass(frozen=True)
class Overview:
    """What the results are: the report's header.

    Attributes
    ----------
    trials : int
        Number of results.
    participants, protocols, plants, controllers, seeds : tuple of str
        The distinct values in the metadata (plants by display name, controllers upper case; the chapter's
        protocols, our plants and NMPC, PID, LQR first, the others in natural order).
    fesmpc_versions, other_versions : tuple
        The fesmpc versions the results record; the other packages' as ``(name, versions)``.
    """

    trials: int
    participants: tuple[str, ...]
    protocols: tuple[str, ...]
    plants: tuple[str, ...]
    controllers: tuple[str, ...]
    seeds: tuple[str, ...]
    fesmpc_versions: tuple[str, ...]
    other_versions: tuple[tuple[str, tuple[str, ...]], ...]


@dataclass(frozen=True)
class Pooled:
    """A cell that holds the mean of several runs.

    Attributes
    ----------
    where : str
        Participant and plant of the cell, e.g. ``"P1, virtual participant"``.
    runs, seeds : int, tuple
        Number of runs pooled and their seeds, in order.
    """

    where: str
    runs: int
    seeds: tuple[Any, ...]


@dataclass(frozen=True)
class WindowSection:
    """One of the chapter's Tables 4.1-4.3 with ours beside it.

    Attributes
    ----------
    protocol : str
        The protocol (``regulation``, ``steps``, ``disturbance``).
    table : Table
        Per window a row [deg]; per participant the chapter's, the virtual participant's, the exact model's column.
    has_results : bool
        Whether any of our columns has a run.
    pooled : tuple of Pooled
        The cells that are the mean of several runs.
    """

    protocol: str
    table: Table
    has_results: bool
    pooled: tuple[Pooled, ...]


@dataclass(frozen=True)
class FindingCheck:
    """One of the chapter's qualitative fatigue findings checked on our numbers.

    Attributes
    ----------
    text : str
        The finding, e.g. ``"PID SSRMS < NMPC SSRMS (...)"``.
    holds : bool or None
        Whether it holds for ours (None: a number is missing).
    lhs, rhs, lhs_value, rhs_value : str, float or None
        The controllers compared (``"NMPC"``, ``"PID"``), left and right, and their numbers in ``unit``.
    unit : str
        Unit of the numbers (``deg``, ``mA``, ``s``).
    """

    text: str
    holds: bool | None
    lhs: str
    lhs_value: float | None
    rhs: str
    rhs_value: float | None
    unit: str


@dataclass(frozen=True)
class FatigueSection:
    """The fatigue comparison of one participant on one plant, with the chapter's numbers beside ours.

    Attributes
    ----------
    participant, plant : str
        The participant and the plant (``virtual``, ``exact``).
    where : str
        Both for the text, e.g. ``"P1, virtual participant"``.
    table : Table
        The metrics (peak torque [N m], SSRMS [deg], RMS current [mA], NT-T [s]): our NMPC and PID, the chapter's.
    checks : tuple of FindingCheck or None
        The findings checked; None without both controllers' results.
    lacking : tuple of str
        The controllers without a result (``"NMPC"``, ``"PID"``).
    all_hold : bool or None
        Whether all findings hold (False where one does not, None where one cannot be checked).
    """

    participant: str
    plant: str
    where: str
    table: Table
    checks: tuple[FindingCheck, ...] | None
    lacking: tuple[str, ...]
    all_hold: bool | None


@dataclass(frozen=True)
class TimingSection:
    """The NMPC's time per step beside the chapter's average.

    Attributes
    ----------
    table : Table
        Per NMPC trial, then our summary and the chapter's average: mean, median, p99, max [ms].
    pooled : bool
        Whether our summary is pooled from the trials (rather than given to the report).
    mean_ms, chapter_mean_ms : float or None, float
        Our mean time per step (None where none was recorded) and the chapter's average [ms].
    ratio : float or None
        Ours / the chapter's mean [-].
    """

    table: Table
    pooled: bool
    mean_ms: float | None
    chapter_mean_ms: float
    ratio: float | None


@dataclass(frozen=True)
class ReportData:
    """Everything the report shows, in its order, before formatting.

    Attributes
    ----------
    overview : Overview
        The header.
    windows : tuple of WindowSection
        Tables 4.1-4.3.
    fatigue : tuple of FatigueSection
        The fatigue comparisons (empty without fatigue results).
    timing : TimingSection
        The computation time.
    """

    overview: Overview
    windows: tuple[WindowSection, ...]
    fatigue: tuple[FatigueSection, ...]
    timing: TimingSection


def _overview(results: list[TrialResult]) -> Overview:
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

    def distinct(key: str, order: Sequence[str] = ()) -> tuple[str, ...]:
        return tuple(_ordered((_meta(r, key) for r in results), order))

    return Overview(
        trials=len(results),
        participants=distinct("participant"),
        protocols=distinct("protocol", _PROTOCOL_ORDER),
        plants=tuple(map(_plant_label, distinct("plant", PLANTS))),
        controllers=tuple(c.upper() for c in distinct("controller", _CONTROLLER_ORDER)),
        seeds=distinct("seed"),
        fesmpc_versions=tuple(sorted(fesmpc_versions, key=_natural_key)),
        other_versions=tuple(
            (name, tuple(sorted(vers, key=_natural_key))) for name, vers in sorted(other_versions.items())
        ),
    )


def _at(values: Sequence[float] | None, i: int) -> float | None:
    return values[i] if values is not None and i < len(values) else None


def _window_labels(chapter_labels: tuple[str, ...], windows: Sequence[Sequence[float]] | None) -> tuple[str, ...]:
    """The row labels of a metric's windows: those the trials ran with (their metadata), keeping what the
    chapter's label says after its times (", disturbances included"); the chapter's where unrecorded."""
    if not windows or len(windows) != len(chapter_labels):
        return chapter_labels
    labels = []
    for w, label in zip(windows, chapter_labels):
        note = label.partition(",")[2]
        labels.append(f"{w[0]:g}–{w[1]:g} s" + (f",{note}" if note else ""))
    return tuple(labels)


def _trial_windows(results: Sequence[TrialResult], protocol: str) -> dict[str, Any]:
    for r in results:
        if r.metadata.get("protocol") == protocol and isinstance(r.metadata.get("windows"), dict):
            return r.metadata["windows"]
    return {}


def _window_section(
    protocol: str,
    number: str,
    title: str,
    metrics: Any,
    cells: dict[str, Any],
    windows_run: dict[str, Any] | None = None,
) -> WindowSection:
    people = list(cells)
    rows = []
    key = {"transient_rms_deg": "transient", "ssrms_deg": "steady"}
    for metric, name, chapter_windows in metrics:
        windows = _window_labels(chapter_windows, (windows_run or {}).get(key[metric]))
        for i, window in enumerate(windows):
            row = []
            for p in people:
                chapter = cells[p]["chapter"] or {}
                row.append(Cell(_at(chapter.get(metric), i), chapter=True))
                for plant in PLANTS:
                    ours = cells[p][plant]
                    row.append(Cell(_at(ours[metric] if ours else None, i)))
            rows.append(Row(f"{name} {window} [deg]", tuple(row)))
    columns = ("metric, window", *[_COLUMNS[k] for _ in people for k in ("chapter", *PLANTS)])
    groups = (("", 1), *[(p, 1 + len(PLANTS)) for p in people])
    pooled = tuple(
        Pooled(f"{p}, {_plant_label(plant)}", c[plant]["runs"], tuple(c[plant]["seeds"]))
        for p, c in cells.items()
        for plant in PLANTS
        if isinstance(c.get(plant), dict) and c[plant]["runs"] > 1
    )
    return WindowSection(
        protocol,
        Table(f"{number}: {title}, NMPC", columns, tuple(rows), groups),
        any(cells[p][plant] for p in people for plant in PLANTS),
        pooled,
    )


def _fatigue_section(participant: str, plant: str, chapter: dict[str, Any], ours: dict[str, Any]) -> FatigueSection:
    where = f"{participant}, {_plant_label(plant)}"
    rows = []
    for metric, name in _FATIGUE_ROWS:
        row = [Cell(_scalar(ours[c][metric]) if ours[c] else None) for c in ("nmpc", "pid")]
        row += [Cell(_scalar(chapter[c][metric]), chapter=True) for c in ("nmpc", "pid")]
        rows.append(Row(name, tuple(row)))
    table = Table(
        f"Fatigue, {where}", ("metric", "NMPC (ours)", "PID (ours)", "NMPC (chapter)", "PID (chapter)"), tuple(rows)
    )
    findings = ours["findings"]
    lacking = tuple(c.upper() for c in ("nmpc", "pid") if ours[c] is None)
    if findings is None:
        return FatigueSection(participant, plant, where, table, None, lacking, None)
    checks = tuple(
        FindingCheck(
            f.text,
            findings[f.key],
            f.lhs.upper(),
            _scalar(ours[f.lhs][f.metric]),
            f.rhs.upper(),
            _scalar(ours[f.rhs][f.metric]),
            f.unit,
        )
        for f in _FINDINGS
    )
    return FatigueSection(participant, plant, where, table, checks, lacking, findings["all_hold"])


def _timing_section(ct: dict[str, Any]) -> TimingSection:
    def ms(us: float | None) -> float | None:
        return None if us is None else us / 1000.0

    rows = [
        Row(
            f"{t['participant']}, {t['protocol']}, {_plant_label(t['plant'])}, seed {t['seed']}",
            tuple(Cell(ms(t[k])) for k in STEP_STATS),
        )
        for t in ct["trials"]
    ]
    summary = ct["summary_us"]
    rows.append(Row(f"ours: {ct['source']}", tuple(Cell(ms(summary[k]) if summary else None) for k in STEP_STATS)))
    chapter_ms = ct["chapter_mean_ms"]
    rows.append(
        Row("chapter (average)", (Cell(chapter_ms, chapter=True, digits=2), *[Cell(None)] * (len(STEP_STATS) - 1)))
    )
    table = Table(
        "NMPC time per controller step", ("trial", "mean [ms]", "median [ms]", "p99 [ms]", "max [ms]"), tuple(rows)
    )
    mean_ms = ms(summary["mean"]) if summary is not None else None
    ratio = summary["mean"] / 1000.0 / chapter_ms if summary is not None else None
    return TimingSection(table, summary is not None and not ct["from_timing"], mean_ms, chapter_ms, ratio)


def report_data(results: Sequence[TrialResult], *, timing: Mapping[str, Any] | None = None) -> ReportData:
    """The report's tables, findings and timing summary as data (the numbers of :func:`tables`, laid out).

    Parameters
    ----------
    results : sequence of TrialResult
        The trials (see :func:`tables` for which fill which cell).
    timing : mapping, optional
        NMPC time per step with keys ``mean``, ``median``, ``p99``, ``max`` [us] (optionally ``source``);
        default: pooled from the NMPC results' ``metrics.step_time_us``.

    Returns
    -------
    ReportData
        The header, Tables 4.1-4.3, one fatigue comparison per participant and plant with results, the timing.

    Raises
    ------
    ValueError
        If a result lacks a metadata key the report needs, or ``timing`` lacks a statistic.
    """
    results = list(results)
    numbers = tables(results, timing=timing)
    windows = tuple(
        _window_section(protocol, number, title, metrics, numbers[protocol], _trial_windows(results, protocol))
        for protocol, number, title, metrics in _WINDOW_TABLES
    )
    fatigue = tuple(
        _fatigue_section(p, plant, entry["chapter"], entry[plant])
        for p, entry in numbers["fatigue"].items()
        for plant in PLANTS
        if entry[plant] is not None
    )
    return ReportData(_overview(results), windows, fatigue, _timing_section(numbers["computation_time"]))
