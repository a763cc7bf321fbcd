"""One trial of a study, as a worker runs it: plain data in, one row out (never an exception).

:func:`run_trial` is a module-level function, so Dask and the local process pool send it to their workers by
reference (the worker imports ``fesmpc``; nothing compiled is shipped by value).
"""

from __future__ import annotations

import math
import time
import traceback
from typing import Any

__all__ = ["run_trial", "row_of", "failed_row", "HYBRID_METRICS"]


#: The hybrid machine's metrics (a protocol with the knee motor), kept where a study lists them in `metrics`.
HYBRID_METRICS: tuple[str, ...] = (
    "motor_rms_Nm",
    "motor_energy_J",
    "handovers",
    "max_handover_dev_deg",
    "final_fitness",
)


def _finite_or_nan(x: Any) -> float:
    return float(x) if x is not None and math.isfinite(float(x)) else math.nan


def row_of(fields: dict[str, Any], metrics: Any, stop_reason: str) -> dict[str, Any]:
    """The kept metrics of a trial as row columns.

    Parameters
    ----------
    fields : dict
        The trial's fields (:class:`~fesmpc.studies.study.TrialSpec`), ``metrics`` naming the kept ones.
    metrics : Metrics
        The trial's metrics.
    stop_reason : str
        How the session ended.
    """
    ss = [float(v) for v in metrics.ssrms_deg]
    tr = [float(v) for v in metrics.transient_rms_deg]
    finite_ss = [v for v in ss if math.isfinite(v)]
    finite_tr = [v for v in tr if math.isfinite(v)]
    all_metrics = {
        "ssrms_max_deg": max(finite_ss) if finite_ss else math.nan,
        "ssrms_mean_deg": sum(finite_ss) / len(finite_ss) if finite_ss else math.nan,
        "transient_rms_max_deg": max(finite_tr) if finite_tr else math.nan,
        "transient_rms_mean_deg": sum(finite_tr) / len(finite_tr) if finite_tr else math.nan,
        "ssrms_deg": ss,
        "transient_rms_deg": tr,
        "rms_current_mA": _finite_or_nan(metrics.rms_current_mA),
        "ntt_s": _finite_or_nan(metrics.ntt_s),
        "peak_torque_Nm": _finite_or_nan(metrics.peak_torque_Nm),
        "stop_reason": stop_reason,
    }
    hybrid = metrics.to_dict()  # the hybrid machine's metrics where the trial had the knee motor
    all_metrics |= {m: _finite_or_nan(hybrid.get(m)) for m in HYBRID_METRICS}
    return {k: all_metrics[k] for k in fields["metrics"]}


def run_trial(fields: dict[str, Any]) -> dict[str, Any]:
    """Run one trial and return its row: the trial's identity, its sampled values (``p_<name>``), the kept
    metrics, ``status`` (``ok`` or ``failed``) and ``error``; plus ``elapsed_s`` and ``worker`` (timing, kept
    apart from the results by the store). A trial that raises is a failed row, not a lost study.

    Parameters
    ----------
    fields : dict
        A :class:`~fesmpc.studies.study.TrialSpec`'s ``fields`` plus its ``key``.
    """
    import os
    import socket

    t0 = time.perf_counter()
    row = _identity(fields)
    try:
        from ..experiments.run import run_protocol
        from .population import build_participant
        from .study import KIND_SETTINGS

        leg = build_participant(fields["base"], fields["values"], fields["member"])
        s = fields["settings"]
        nmpc = {k: s[k] for k in KIND_SETTINGS.get(s["kind"], ()) if k in s}
        if fields["model"] == "own" or fields["nominal"] is None:
            result = run_protocol(
                fields["protocol"], leg, plant=fields["plant"], controller=s["kind"], seed=fields["seed"], **nmpc
            )
        else:
            controller = build_participant(fields["nominal"], {}, fields["nominal"])
            result = run_protocol(
                fields["protocol"],
                controller,
                plant=fields["plant"],
                controller=s["kind"],
                seed=fields["seed"],
                plant_participant=leg,
                **nmpc,
            )
        if fields.get("series_dir"):
            result.save(fields["series_dir"], overwrite=True)
        row.update(row_of(fields, result.metrics, str(result.metadata.get("stop_reason", "completed"))))
        row["status"], row["error"] = "ok", ""
    except Exception as err:  # noqa: BLE001 - not a safety guard (a simulation): a trial that raises is one failed row with its traceback, and the study goes on
        row = failed_row(fields, f"{type(err).__name__}: {err}", traceback.format_exc(limit=6))
    row["elapsed_s"] = time.perf_counter() - t0
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    return row


def _identity(fields: dict[str, Any]) -> dict[str, Any]:
    """The row's identity: the trial's fields and its sampled values (``p_<name>``)."""
    row: dict[str, Any] = {
        k: fields[k] for k in ("key", "participant", "member", "protocol", "controller", "seed", "plant", "model")
    }
    row.update({f"p_{k}": float(v) for k, v in sorted(fields["values"].items())})
    return row


def failed_row(fields: dict[str, Any], error: str, traceback_text: str = "") -> dict[str, Any]:
    """The row of a trial that gave no result: its identity, every kept metric empty (NaN, or an empty list or
    text), ``status`` ``failed`` and ``error``.

    Parameters
    ----------
    fields : dict
        The trial's fields with its ``key`` (as given to :func:`run_trial`).
    error : str
        What went wrong, for people.
    traceback_text : str
        The traceback, where there is one.
    """
    row = _identity(fields)
    row.update(
        {
            m: ([] if m in ("ssrms_deg", "transient_rms_deg") else "" if m == "stop_reason" else math.nan)
            for m in fields["metrics"]
        }
    )
    row["status"], row["error"], row["traceback"] = "failed", error, traceback_text
    return row
