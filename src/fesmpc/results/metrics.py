"""The chapter's metrics: RMS angle errors over windows, RMS current, NT-T integral, peak torque, step times."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..errors import InputError
from .series import TimeSeries
from .trial import Metrics

__all__ = [
    "rms_error_deg",
    "rms_current_mA",
    "ntt_integral_s",
    "peak_torque_Nm",
    "step_time_stats_us",
    "hybrid_metrics",
    "compute_metrics",
]

#: After a hand-over, how long its deviation is watched [s].
HANDOVER_WINDOW_S = 2.0


def rms_error_deg(series: TimeSeries, window: tuple[float, float]) -> float:
    """RMS of the measured angle minus the reference over a window [deg] (NaN if no samples).

    Parameters
    ----------
    series : TimeSeries
        The trial.
    window : (float, float)
        ``(t0, t1)`` [s]; samples with ``t0 <= t < t1``. Samples without a valid reading (a sensor fault
        recorded as NaN) or without a reference are left out.
    """
    m = series.window(*window) & np.isfinite(series.theta_ref) & np.isfinite(series.theta)
    if not m.any():
        return math.nan
    e = np.rad2deg(series.theta[m] - series.theta_ref[m])
    return float(np.sqrt(np.mean(e**2)))


def rms_current_mA(series: TimeSeries, window: tuple[float, float]) -> float:
    """RMS stimulation current over a window [mA] (NaN if no samples).

    Parameters
    ----------
    series : TimeSeries
        The trial.
    window : (float, float)
        ``(t0, t1)`` [s].
    """
    m = series.window(*window)
    if not m.any():
        return math.nan
    return float(np.sqrt(np.mean(series.current_mA[m] ** 2)))


def peak_torque_Nm(test: TimeSeries) -> float:
    """Peak load-cell torque of an isometric test [N m]."""
    return float(np.max(test.torque)) if len(test) else math.nan


def ntt_integral_s(test: TimeSeries, peak: float, dt: float) -> float:
    """Normalised torque-time integral: ``sum(torque / peak) * dt`` over the test [s] (rectangle rule on
    the samples, each held for one period).

    Parameters
    ----------
    test : TimeSeries
        The isometric test.
    peak : float
        Peak torque of the first test, for normalisation [N m].
    dt : float
        Sampling period [s].
    """
    if not (math.isfinite(peak) and peak > 0):
        raise InputError(f"peak torque for normalisation must be > 0 N m, got {peak!r}")
    return float(np.sum(test.torque / peak) * dt)


def step_time_stats_us(series: TimeSeries) -> dict[str, float]:
    """Controller time per step where regulation is on: ``mean``, ``median``, ``p99``, ``max`` [us].

    Samples in which the controller did not run (its time is NaN: a sensor fault, the supervisor holding
    stimulation off) are left out.

    Parameters
    ----------
    series : TimeSeries
        The trial (its ``step_time`` column).
    """
    m = np.isfinite(series.theta_ref)
    st = series.step_time[m] * 1e6 if m.any() else series.step_time * 1e6
    st = st[np.isfinite(st)]
    if len(st) == 0:
        return {"mean": math.nan, "median": math.nan, "p99": math.nan, "max": math.nan}
    return {
        "mean": float(np.mean(st)),
        "median": float(np.median(st)),
        "p99": float(np.percentile(st, 99)),
        "max": float(np.max(st)),
    }


def hybrid_metrics(
    series: TimeSeries,
    current_window: tuple[float, float],
    handovers: Sequence[tuple[float, str]] | None,
    dt: float,
) -> dict[str, Any]:
    """The hybrid machine's metrics (the fields of :class:`Metrics` from ``motor_rms_Nm`` on).

    Parameters
    ----------
    series : TimeSeries
        The regulation, with the motor's columns.
    current_window : (float, float)
        Window of the RMS torque [s] (the protocol's current window).
    handovers : sequence of (float, str), optional
        ``(t [s], to)`` of each hand-over, ``to`` ``"motor"`` or ``"fes"`` (None: no switcher).
    dt : float
        Sampling period [s].
    """
    w = series.window(*current_window)
    tau = np.nan_to_num(series.motor_Nm)
    out: dict[str, Any] = {
        "motor_rms_Nm": float(np.sqrt(np.mean(tau[w] ** 2))) if w.any() else math.nan,
        "motor_energy_J": float(np.sum(np.abs(tau * np.nan_to_num(series.omega_est))) * dt),
    }
    fit = series.mu_true[np.isfinite(series.mu_true)]
    fit = fit if len(fit) else series.mu_est[np.isfinite(series.mu_est)]
    out["final_fitness"] = float(fit[-1]) if len(fit) else math.nan
    if handovers is None:
        return out
    err = np.abs(np.rad2deg(series.theta - series.theta_ref))
    devs = [np.nanmax(err[series.window(t, t + HANDOVER_WINDOW_S)], initial=0.0) for t, _ in handovers]
    on = np.isfinite(series.theta_ref)
    start, end = (float(series.t[on][0]), float(series.t[-1]) + dt) if on.any() else (0.0, 0.0)
    on_fes, since, active = 0.0, start, "fes"
    for t, to in handovers:
        if active == "fes":
            on_fes += t - since
        since, active = t, to
    on_fes += (end - since) if active == "fes" else 0.0
    out |= {
        "handovers": len(handovers),
        "max_handover_dev_deg": float(max(devs)) if devs else math.nan,
        "time_on_fes_s": on_fes,
    }
    return out


def compute_metrics(
    series: TimeSeries,
    transient_windows: Sequence[tuple[float, float]],
    steady_windows: Sequence[tuple[float, float]],
    current_window: tuple[float, float],
    *,
    pre: TimeSeries | None = None,
    post: TimeSeries | None = None,
    dt: float = 0.01,
    handovers: Sequence[tuple[float, str]] | None = None,
) -> Metrics:
    """All metrics of a trial.

    Parameters
    ----------
    series : TimeSeries
        The regulation phase.
    transient_windows, steady_windows : sequence of (float, float)
        Windows of the transient and steady-state RMS errors [s].
    current_window : (float, float)
        Window of the RMS current [s].
    pre, post : TimeSeries, optional
        Isometric tests before (peak torque) and after (NT-T integral) the regulation.
    dt : float
        Sampling period [s].
    handovers : sequence of (float, str), optional
        The switcher's hand-overs, ``(t [s], to)`` (see :func:`hybrid_metrics`).
    """
    peak = peak_torque_Nm(pre) if pre is not None else None
    ntt = ntt_integral_s(post, peak, dt) if (post is not None and peak is not None) else None
    return Metrics(
        transient_rms_deg=[rms_error_deg(series, w) for w in transient_windows],
        ssrms_deg=[rms_error_deg(series, w) for w in steady_windows],
        rms_current_mA=rms_current_mA(series, current_window),
        step_time_us=step_time_stats_us(series),
        ntt_s=ntt,
        peak_torque_Nm=peak,
        **(hybrid_metrics(series, current_window, handovers, dt) if series.has_motor else {}),
    )
