"""The data of the report's tables: which results fill which cell, with which number, beside which of the chapter's.

Plain data, no formatting: :func:`tables` gives the numbers (nested dicts), :func:`report_data` lays them out as
the report's tables (:class:`Table`: row labels and :class:`Cell` numbers), the fatigue findings and the
timing summary; :mod:`fesmpc.analysis.report` prints them as Markdown and HTML.

Which results fill which cell
-----------------------------
Tables 4.1-4.3 compare, per participant, the chapter's experiment with our NMPC runs of the same protocol on
the virtual participant (``metadata["plant"] == "virtual"``, the stand-in for the chapter's experiments) and on
the exact model (``"exact"``, the chapter's simulations). Results of other controllers are not in these tables.
Where several runs (e.g. seeds) fall into one cell, ours is their mean and the table's note says so.
"""

from __future__ import annotations

import copy
import math
import re
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ..errors import InputError
from ..results.chapter import CHAPTER
from ..results import TrialResult
from .figures import PLANT_LABELS

__all__ = ["tables", "report_data", "Cell", "Row", "Table", "Overview", "Pooled", "WindowSection",
           "FindingCheck", "FatigueSection", "TimingSection", "ReportData", "PLANTS", "STEP_STATS"]

#: The plants of our columns, in their order.
PLANTS = ("virtual", "exact")
#: The statistics of the controller's time per step, in the timing table's order.
STEP_STATS = ("mean", "median", "p99", "max")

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
_COLUMNS = {"chapter": "chapter (experiment)", "virtual": "ours (virtual participant)", "exact": "ours (exact model)"}
_PROTOCOL_ORDER = ("regulation", "steps", "disturbance", "fatigue")
_CONTROLLER_ORDER = ("nmpc", "pid", "lqr")
_FATIGUE_ROWS = (
    ("peak_torque_Nm", "peak torque, pre-regulation test [N m]"),
    ("ssrms_deg", "SSRMS 10–60 s [deg]"),
    ("rms_current_mA", "RMS current 5–60 s [mA]"),
    ("ntt_s", "NT-T integral, post-regulation test [s]"),
)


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


def _plant_label(plant: str) -> str:
    return PLANT_LABELS.get(plant, plant)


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


def _pooled_summary(trials: list[dict[str, Any]]) -> tuple[dict[str, float] | None, str]:
    """The mean of the trials' means, the median of their medians, the largest p99 and maximum [us]."""
    complete = [t for t in trials if all(t[k] is not None for k in STEP_STATS)]
    if not complete:
        return None, "no NMPC trial"
    summary = {
        "mean": float(np.mean([t["mean"] for t in complete])),
        "median": float(np.median([t["median"] for t in complete])),
        "p99": max(t["p99"] for t in complete),
        "max": max(t["max"] for t in complete),
    }
    return summary, f"all {len(complete)} NMPC trial(s)"


def _computation_time(results: list[TrialResult], timing: Mapping[str, Any] | None) -> dict[str, Any]:
    trials = []
    for r in results:
        if str(_meta(r, "controller")) != "nmpc":
            continue
        st = r.metrics.step_time_us or {}
        trials.append({
            "participant": str(_meta(r, "participant")), "protocol": str(_meta(r, "protocol")),
            "plant": str(_meta(r, "plant")), "seed": _meta(r, "seed"),
            **{k: (float(st[k]) if st.get(k) is not None else None) for k in STEP_STATS},
        })
    if timing is not None:
        missing = [k for k in STEP_STATS if k not in timing]
        if missing:
            raise InputError(f"`timing` must have the keys mean, median, p99, max [us]; missing {missing}, "
                             f"got {sorted(timing)}")
        summary: dict[str, float] | None = {k: float(timing[k]) for k in STEP_STATS}
        source = str(timing.get("source", "the timing given to the report"))
    else:
        summary, source = _pooled_summary(trials)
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
                                                  controller="nmpc")) for plant in PLANTS}}
            for p in people
        }
    fatigue: dict[str, Any] = {}
    fatigue_results = _matching(results, protocol="fatigue")
    for p in _ordered(_meta(r, "participant") for r in fatigue_results):
        entry: dict[str, Any] = {"chapter": copy.deepcopy(CHAPTER["fatigue"])}
        for plant in PLANTS:
            nmpc, pid = (_ours_fatigue(_matching(fatigue_results, participant=p, plant=plant, controller=c))
                         for c in ("nmpc", "pid"))
            entry[plant] = None if nmpc is None and pid is None else {"nmpc": nmpc, "pid": pid,
                                                                      "findings": _findings(nmpc, pid)}
        fatigue[p] = entry
    out["fatigue"] = fatigue
    out["computation_time"] = _computation_time(results, timing)
    return out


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
        trials=len(results), participants=distinct("participant"), protocols=distinct("protocol", _PROTOCOL_ORDER),
        plants=tuple(map(_plant_label, distinct("plant", PLANTS))),
        controllers=tuple(c.upper() for c in distinct("controller", _CONTROLLER_ORDER)), seeds=distinct("seed"),
        fesmpc_versions=tuple(sorted(fesmpc_versions, key=_natural_key)),
        other_versions=tuple((name, tuple(sorted(vers, key=_natural_key)))
                             for name, vers in sorted(other_versions.items())),
    )


def _at(values: Sequence[float] | None, i: int) -> float | None:
    return values[i] if values is not None and i < len(values) else None


def _window_section(protocol: str, number: str, title: str, metrics: Any, cells: dict[str, Any]) -> WindowSection:
    people = list(cells)
    rows = []
    for metric, name, windows in metrics:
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
    pooled = tuple(Pooled(f"{p}, {_plant_label(plant)}", c[plant]["runs"], tuple(c[plant]["seeds"]))
                   for p, c in cells.items() for plant in PLANTS
                   if isinstance(c.get(plant), dict) and c[plant]["runs"] > 1)
    return WindowSection(protocol, Table(f"{number}: {title}, NMPC", columns, tuple(rows), groups),
                         any(cells[p][plant] for p in people for plant in PLANTS), pooled)


def _fatigue_section(participant: str, plant: str, chapter: dict[str, Any], ours: dict[str, Any]) -> FatigueSection:
    where = f"{participant}, {_plant_label(plant)}"
    rows = []
    for metric, name in _FATIGUE_ROWS:
        row = [Cell(_scalar(ours[c][metric]) if ours[c] else None) for c in ("nmpc", "pid")]
        row += [Cell(_scalar(chapter[c][metric]), chapter=True) for c in ("nmpc", "pid")]
        rows.append(Row(name, tuple(row)))
    table = Table(f"Fatigue, {where}", ("metric", "NMPC (ours)", "PID (ours)", "NMPC (chapter)", "PID (chapter)"),
                  tuple(rows))
    findings = ours["findings"]
    lacking = tuple(c.upper() for c in ("nmpc", "pid") if ours[c] is None)
    if findings is None:
        return FatigueSection(participant, plant, where, table, None, lacking, None)
    checks = tuple(FindingCheck(f.text, findings[f.key], f.lhs.upper(), _scalar(ours[f.lhs][f.metric]),
                                f.rhs.upper(), _scalar(ours[f.rhs][f.metric]), f.unit) for f in _FINDINGS)
    return FatigueSection(participant, plant, where, table, checks, lacking, findings["all_hold"])


def _timing_section(ct: dict[str, Any]) -> TimingSection:
    def ms(us: float | None) -> float | None:
        return None if us is None else us / 1000.0

    rows = [Row(f"{t['participant']}, {t['protocol']}, {_plant_label(t['plant'])}, seed {t['seed']}",
                tuple(Cell(ms(t[k])) for k in STEP_STATS)) for t in ct["trials"]]
    summary = ct["summary_us"]
    rows.append(Row(f"ours: {ct['source']}", tuple(Cell(ms(summary[k]) if summary else None) for k in STEP_STATS)))
    chapter_ms = ct["chapter_mean_ms"]
    rows.append(Row("chapter (average)", (Cell(chapter_ms, chapter=True, digits=2),
                                          *[Cell(None)] * (len(STEP_STATS) - 1))))
    table = Table("NMPC time per controller step", ("trial", "mean [ms]", "median [ms]", "p99 [ms]", "max [ms]"),
                  tuple(rows))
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
    windows = tuple(_window_section(protocol, number, title, metrics, numbers[protocol])
                    for protocol, number, title, metrics in _WINDOW_TABLES)
    fatigue = tuple(_fatigue_section(p, plant, entry["chapter"], entry[plant])
                    for p, entry in numbers["fatigue"].items() for plant in PLANTS if entry[plant] is not None)
    return ReportData(_overview(results), windows, fatigue, _timing_section(numbers["computation_time"]))
