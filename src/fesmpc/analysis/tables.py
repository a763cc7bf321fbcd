"""The data of the report's tables: which results fill which cell, with which number, beside which of the chapter's.

Plain data, no formatting: :func:`tables` gives the numbers (nested dicts); :func:`fesmpc.analysis.sections.report_data`
lays them out as the report's tables, the fatigue findings and the timing summary;
:mod:`fesmpc.analysis.report` prints them as Markdown and HTML.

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
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import InputError
from ..results import TrialResult
from ..results.chapter import CHAPTER
from .figures import PLANT_LABELS

__all__ = ["tables", "PLANTS", "STEP_STATS"]

#: The plants of our columns, in their order.
PLANTS = ("virtual", "exact")
#: The statistics of the controller's time per step, in the timing table's order.
STEP_STATS = ("mean", "median", "p99", "max")

#: The chapter's tables: protocol, table number, title, and per metric its name and window labels.
_WINDOW_TABLES: tuple[tuple[str, str, str, tuple[tuple[str, str, tuple[str, ...]], ...]], ...] = (
    (
        "regulation",
        "Table 4.1",
        "regulation at 40 deg",
        (("transient_rms_deg", "transient RMS", ("5–10 s",)), ("ssrms_deg", "SSRMS", ("10–30 s",))),
    ),
    (
        "steps",
        "Table 4.2",
        "changing reference (40, 20, 60 deg)",
        (
            ("transient_rms_deg", "transient RMS", ("5–10 s", "15–20 s", "25–30 s")),
            ("ssrms_deg", "SSRMS", ("10–15 s", "20–25 s", "30–35 s")),
        ),
    ),
    (
        "disturbance",
        "Table 4.3",
        "disturbance rejection",
        (
            ("transient_rms_deg", "transient RMS", ("5–10 s",)),
            ("ssrms_deg", "SSRMS", ("10–30 s, disturbances included",)),
        ),
    ),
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
    _Finding(
        "pid_ssrms_lower",
        "PID SSRMS < NMPC SSRMS (the PID keeps the angle better)",
        "ssrms_deg",
        "deg",
        "pid",
        "<",
        "nmpc",
    ),
    _Finding(
        "pid_current_higher",
        "PID RMS current > NMPC RMS current (by raising the current)",
        "rms_current_mA",
        "mA",
        "pid",
        ">",
        "nmpc",
    ),
    _Finding(
        "nmpc_ntt_higher",
        "NMPC NT-T > PID NT-T (the PID leaves the muscle more fatigued)",
        "ntt_s",
        "s",
        "nmpc",
        ">",
        "pid",
    ),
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
    present = [v for v in values if v is not None]
    if len(present) < len(values):
        return None
    return float(np.mean(present))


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
        trials.append(
            {
                "participant": str(_meta(r, "participant")),
                "protocol": str(_meta(r, "protocol")),
                "plant": str(_meta(r, "plant")),
                "seed": _meta(r, "seed"),
                **{k: (float(st[k]) if st.get(k) is not None else None) for k in STEP_STATS},
            }
        )
    if timing is not None:
        missing = [k for k in STEP_STATS if k not in timing]
        if missing:
            raise InputError(
                f"`timing` must have the keys mean, median, p99, max [us]; missing {missing}, got {sorted(timing)}"
            )
        summary: dict[str, float] | None = {k: float(timing[k]) for k in STEP_STATS}
        source = str(timing.get("source", "the timing given to the report"))
    else:
        summary, source = _pooled_summary(trials)
    return {
        "chapter_mean_ms": float(CHAPTER["computation_time_ms"]),
        "trials": trials,
        "summary_us": summary,
        "source": source,
        "from_timing": timing is not None,
    }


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
    people = _ordered(_meta(r, "participant") for r in results) or _ordered(CHAPTER["regulation"]["ssrms_deg"])
    out: dict[str, Any] = {}
    for protocol, *_ in _WINDOW_TABLES:
        out[protocol] = {
            p: {
                "chapter": _chapter_windows(protocol, p),
                **{
                    plant: _ours_windows(
                        _matching(results, participant=p, protocol=protocol, plant=plant, controller="nmpc")
                    )
                    for plant in PLANTS
                },
            }
            for p in people
        }
    fatigue: dict[str, Any] = {}
    fatigue_results = _matching(results, protocol="fatigue")
    for p in _ordered(_meta(r, "participant") for r in fatigue_results):
        entry: dict[str, Any] = {"chapter": copy.deepcopy(CHAPTER["fatigue"])}
        for plant in PLANTS:
            nmpc, pid = (
                _ours_fatigue(_matching(fatigue_results, participant=p, plant=plant, controller=c))
                for c in ("nmpc", "pid")
            )
            entry[plant] = (
                None if nmpc is None and pid is None else {"nmpc": nmpc, "pid": pid, "findings": _findings(nmpc, pid)}
            )
        fatigue[p] = entry
    out["fatigue"] = fatigue
    out["computation_time"] = _computation_time(results, timing)
    return out
