"""Figures in the style of the chapter (Fig. 4.2-4.5) drawn from :class:`~fesmpc.results.TrialResult` objects.

The figures are plain :class:`matplotlib.figure.Figure` objects: no pyplot, no backend selection, so importing
this module never changes the backend of a user's notebook. Jupyter's inline backend displays them like any
Figure; :func:`save_figure` writes them; :func:`plot_trial` also draws into Axes the caller owns.

Angles are plotted in degrees, the stimulation current in mA, activation and normalised torque without unit,
time in seconds.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure, FigureBase

from ..errors import InputError
from ..results import TimeSeries, TrialResult, ntt_integral_s

__all__ = [
    "PLANT_LABELS",
    "plot_trial",
    "plot_comparison",
    "plot_fatigue",
    "plot_contenders",
    "plot_fatigue_tradeoff",
    "save_figure",
]

#: Display names of the plants (``metadata["plant"]``): the chapter's "simulation" and "experiment" curves.
PLANT_LABELS: dict[str, str] = {"exact": "exact model", "virtual": "virtual participant"}

_DEG_PER_RAD = 180.0 / math.pi
_REFERENCE_STYLE: dict[str, Any] = {"color": "black", "linestyle": "--", "linewidth": 1.0}
_TRUE_ACTIVATION_STYLE: dict[str, Any] = {"linestyle": ":", "linewidth": 1.5}
#: Settings that make the SVG output byte-for-byte reproducible (element ids are hashed with this salt); keyed
#: by Any because matplotlib's stubs type rc keys as a Literal of every rc name.
_SAVE_RC: dict[Any, Any] = {"svg.hashsalt": "fesmpc", "svg.fonttype": "path"}


# ----------------------------------------------------------------------------------------- helpers
def _root_figure(fig: FigureBase) -> Figure:
    """The top-level Figure holding ``fig`` (a Figure or a SubFigure)."""
    while not isinstance(fig, Figure):
        fig = fig.figure
    return fig


def _three_axes(ax: Sequence[Axes] | None, *, figsize: tuple[float, float]) -> tuple[Figure, tuple[Axes, Axes, Axes]]:
    """New figure with three stacked panels sharing the time axis, or the caller's three Axes."""
    if ax is None:
        fig = Figure(figsize=figsize, layout="constrained")
        axes = fig.subplots(3, 1, sharex=True)
        return fig, (axes[0], axes[1], axes[2])
    if isinstance(ax, Axes):
        raise InputError("`ax` must be a sequence of 3 Axes (the angle, current and activation panels), got one Axes")
    axes = tuple(ax)
    if len(axes) != 3 or not all(isinstance(a, Axes) for a in axes):
        kinds = [type(a).__name__ for a in axes]
        raise InputError(f"`ax` must be a sequence of 3 Axes, got {len(axes)} item(s): {kinds}")
    return _root_figure(axes[0].figure), (axes[0], axes[1], axes[2])


def _set_label_once(
    ax: Axes, *, title: str | None = None, xlabel: str | None = None, ylabel: str | None = None
) -> None:
    """Label an Axes without overwriting labels it already has (so overlays keep the caller's labels)."""
    if title is not None and not ax.get_title():
        ax.set_title(title, loc="left", fontsize="medium")
    if xlabel is not None and not ax.get_xlabel():
        ax.set_xlabel(xlabel)
    if ylabel is not None and not ax.get_ylabel():
        ax.set_ylabel(ylabel)


def _style_trial_axes(axes: tuple[Axes, Axes, Axes]) -> None:
    a_angle, a_current, a_act = axes
    _set_label_once(a_angle, title="(a) knee angle", ylabel="knee angle [deg]")
    _set_label_once(a_current, title="(b) stimulation", ylabel="stimulation current [mA]")
    _set_label_once(a_act, title="(c) activation", ylabel="activation [-]", xlabel="time [s]")
    for a in axes:
        a.grid(True, linewidth=0.5, alpha=0.5)


def _has_line(ax: Axes, x: np.ndarray, y: np.ndarray) -> bool:
    """Whether ``ax`` already shows a line with exactly these data (NaNs compared equal)."""
    for line in ax.get_lines():
        lx = np.asarray(line.get_xdata(), dtype=float)
        ly = np.asarray(line.get_ydata(), dtype=float)
        if lx.shape == x.shape and np.array_equal(lx, x, equal_nan=True) and np.array_equal(ly, y, equal_nan=True):
            return True
    return False


def _with(label: str | None, what: str) -> str:
    return what if label is None else f"{label}: {what}"


def _same_reference(results: Sequence[TrialResult]) -> bool:
    """Whether all results have the same reference at the same times (then it is drawn and named once)."""
    first = results[0].series
    return all(
        r.series.t.shape == first.t.shape
        and np.array_equal(r.series.t, first.t)
        and np.array_equal(r.series.theta_ref, first.theta_ref, equal_nan=True)
        for r in results
    )


def _draw_reference(ax: Axes, t: np.ndarray, theta_ref_rad: np.ndarray, label: str) -> None:
    """Dashed reference [deg], unless it is absent (all NaN) or the same reference is drawn already."""
    ref_deg = theta_ref_rad * _DEG_PER_RAD
    if np.isfinite(ref_deg).any() and not _has_line(ax, t, ref_deg):
        ax.plot(t, ref_deg, label=label, **_REFERENCE_STYLE)


def _draw_trial(
    axes: tuple[Axes, Axes, Axes], result: TrialResult, *, label: str | None, color: str | None, reference_label: str
) -> None:
    """Draw one result into the three panels; every line of the result shares the angle line's colour."""
    s = result.series
    a_angle, a_current, a_act = axes
    (angle_line,) = a_angle.plot(s.t, s.theta * _DEG_PER_RAD, color=color, label=label or "measured")
    line_color = angle_line.get_color()
    _draw_reference(a_angle, s.t, s.theta_ref, reference_label)
    a_current.plot(s.t, s.current_mA, color=line_color, label=label or "current")
    a_act.plot(s.t, s.a_est, color=line_color, label=_with(label, "estimated"))
    if np.isfinite(s.a_true).any():
        a_act.plot(s.t, s.a_true, color=line_color, label=_with(label, "true"), **_TRUE_ACTIVATION_STYLE)


def _legends(axes: Sequence[Axes]) -> None:
    for a in axes:
        a.legend(loc="best", fontsize="small")


def _describe(result: TrialResult) -> str:
    """Short title from the metadata, e.g. ``"P1, regulation, virtual participant, NMPC"``."""
    md = result.metadata
    plant = str(md.get("plant", ""))
    parts = [
        str(md.get("participant", "")),
        str(md.get("protocol", "")),
        PLANT_LABELS.get(plant, plant),
        str(md.get("controller", "")).upper(),
    ]
    return ", ".join(p for p in parts if p)


def _default_labels(results: Sequence[TrialResult]) -> list[str]:
    """Labels from the metadata: the plant, then controller, participant and seed until they are distinct."""
    md = [r.metadata for r in results]
    labels = [PLANT_LABELS.get(str(m.get("plant", "")), str(m.get("plant", "result"))) for m in md]
    extras = (
        lambda m: str(m.get("controller", "")).upper(),
        lambda m: str(m.get("participant", "")),
        lambda m: f"seed {m.get('seed', '')}",
    )
    for extra in extras:
        if len(set(labels)) == len(labels):
            break
        labels = [f"{lab}, {extra(m)}" for lab, m in zip(labels, md)]
    if len(set(labels)) != len(labels):
        labels = [f"{lab} #{i + 1}" for i, lab in enumerate(labels)]
    return labels


def _peak_torque(result: TrialResult, pre: TimeSeries) -> float:
    """The pre-regulation test's peak torque [N m]: the metric if recorded, else the series' maximum."""
    peak = result.metrics.peak_torque_Nm
    if peak is None:
        peak = float(np.nanmax(pre.torque)) if len(pre) else math.nan
    if not (math.isfinite(peak) and peak > 0):
        raise InputError(f"the peak torque of the pre-regulation isometric test must be positive, got {peak!r} N m")
    return float(peak)


def _ntt_s(result: TrialResult, post: TimeSeries, peak: float) -> float:
    """The NT-T integral [s]: the metric if recorded, else :func:`~fesmpc.results.ntt_integral_s` of the
    post-regulation test (the metric's own rectangle rule) with the test's sampling period, the median step of
    its time stamps (NaN for a test of fewer than two samples, which has no period)."""
    if result.metrics.ntt_s is not None:
        return float(result.metrics.ntt_s)
    if len(post) < 2:
        return math.nan
    return ntt_integral_s(post, peak, float(np.median(np.diff(post.t))))


# ----------------------------------------------------------------------------------------- public
def plot_trial(result: TrialResult, ax: Sequence[Axes] | None = None, *, label: str | None = None) -> Figure:
    """Plot one trial as the chapter does (its figures 4.2-4.4): angle and reference, current, activation.

    Parameters
    ----------
    result : TrialResult
        The trial; its regulation series is drawn.
    ax : sequence of 3 matplotlib Axes, optional
        Panels to draw into, top to bottom: (a) knee angle [deg] with the reference (dashed), (b) stimulation
        current [mA], (c) activation [-] (estimated, solid; true, dotted, where the series has it). Drawing
        several results into the same panels overlays them; a reference identical to one already drawn is not
        drawn again. Default: a new figure with three panels sharing the time axis [s].
    label : str, optional
        Legend label of this result's lines (default: "measured", "estimated", "true").

    Returns
    -------
    matplotlib.figure.Figure
        The figure holding the panels (a new one, or the one of ``ax``).

    Raises
    ------
    ValueError
        If ``ax`` is not a sequence of exactly three Axes.
    """
    new = ax is None
    fig, axes = _three_axes(ax, figsize=(7.0, 7.0))
    _draw_trial(
        axes, result, label=label, color=None, reference_label="reference" if label is None else f"reference ({label})"
    )
    _style_trial_axes(axes)
    _legends((axes[0], axes[2]) if label is None else axes)
    if new:
        fig.suptitle(_describe(result))
    return fig


def plot_comparison(
    results: Sequence[TrialResult], labels: Sequence[str] | None = None, title: str | None = None
) -> Figure:
    """Overlay several trials on the same three panels, e.g. the exact model and the virtual participant.

    The chapter's figures show its "simulation" (here: the exact plant) and its "experiment" (here: the virtual
    participant) on the same axes; this is that figure for any number of results.

    Parameters
    ----------
    results : sequence of TrialResult
        The trials, drawn in order with the colours C0, C1, ...
    labels : sequence of str, optional
        One legend label per result. Default: from the metadata ("exact model", "virtual participant"), with
        controller, participant and seed added where needed to tell the results apart.
    title : str, optional
        Figure title. Default: the participant and protocol where all results share them.

    Returns
    -------
    matplotlib.figure.Figure
        Three panels sharing the time axis [s]: (a) knee angle [deg] and reference (dashed), (b) stimulation
        current [mA], (c) activation [-] (estimated solid, true dotted).

    Raises
    ------
    ValueError
        If ``results`` is empty or ``labels`` does not have one entry per result.
    """
    results = list(results)
    if not results:
        raise InputError("plot_comparison needs at least one result, got none")
    if labels is None:
        labels = _default_labels(results)
    labels = [str(lab) for lab in labels]
    if len(labels) != len(results):
        raise InputError(f"`labels` must have one entry per result ({len(results)}), got {len(labels)}")
    same_reference = _same_reference(results)
    fig, axes = _three_axes(None, figsize=(7.5, 8.0))
    for i, (result, label) in enumerate(zip(results, labels)):
        _draw_trial(
            axes,
            result,
            label=label,
            color=f"C{i % 10}",
            reference_label="reference" if same_reference else f"reference ({label})",
        )
    _style_trial_axes(axes)
    _legends(axes)
    if title is None:
        common = []
        for key in ("participant", "protocol"):
            values = {str(r.metadata.get(key, "")) for r in results}
            if len(values) == 1 and "" not in values:
                common.append(values.pop())
        title = ", ".join(common)
    if title:
        fig.suptitle(title)
    return fig


def plot_fatigue(nmpc: TrialResult, pid: TrialResult) -> Figure:
    """The fatigue comparison of NMPC and PID (Fig. 4.5 style).

    Parameters
    ----------
    nmpc, pid : TrialResult
        Fatigue-protocol trials of the two controllers, each with ``isometric_pre`` (2 s) and ``isometric_post``
        (30 s) series. Legend labels come from ``metadata["controller"]`` (default "NMPC", "PID").

    Returns
    -------
    matplotlib.figure.Figure
        Three panels: (a) torque of the pre-regulation isometric test divided by its own peak [-];
        (b) the regulation's knee angle [deg] with the reference (dashed); (c) torque of the post-regulation
        isometric test divided by the pre-test peak [-], with each controller's normalised torque-time integral
        NT-T [s] in the legend (``metrics.ntt_s``, or where the metric is not recorded the same integral,
        :func:`~fesmpc.results.ntt_integral_s`, of the plotted curve with the test's sampling period). Time
        axes [s].

    Raises
    ------
    ValueError
        If a result lacks an isometric test or its pre-test peak torque is not positive.
    """
    fig = Figure(figsize=(7.5, 8.0), layout="constrained")
    a_pre, a_reg, a_post = fig.subplots(3, 1)
    runs = ((nmpc, "NMPC", "C0"), (pid, "PID", "C1"))
    labels = [str(r.metadata.get("controller", default)).upper() for r, default, _ in runs]
    same_reference = _same_reference([nmpc, pid])
    for (result, _, color), label in zip(runs, labels):
        pre, post = result.isometric_pre, result.isometric_post
        if pre is None or post is None:
            missing = " and ".join(n for n, s in (("isometric_pre", pre), ("isometric_post", post)) if s is None)
            raise InputError(f"plot_fatigue needs both isometric tests; the {label} result has no {missing}")
        peak = _peak_torque(result, pre)
        a_pre.plot(pre.t, pre.torque / peak, color=color, label=f"{label} (peak {peak:.1f} N m)")
        a_reg.plot(result.series.t, result.series.theta * _DEG_PER_RAD, color=color, label=label)
        post_norm = post.torque / peak
        ntt = _ntt_s(result, post, peak)
        a_post.plot(post.t, post_norm, color=color, label=f"{label} (NT-T = {ntt:.1f} s)")
    for (result, _, _), label in zip(runs, labels):  # after the angles, so the legend lists them first
        s = result.series
        _draw_reference(a_reg, s.t, s.theta_ref, "reference" if same_reference else f"reference ({label})")
    _set_label_once(a_pre, title="(a) isometric test before regulation", xlabel="time [s]", ylabel="torque / peak [-]")
    _set_label_once(a_reg, title="(b) regulation with fatigue", xlabel="time [s]", ylabel="knee angle [deg]")
    _set_label_once(
        a_post, title="(c) isometric test after regulation", xlabel="time [s]", ylabel="torque / pre-test peak [-]"
    )
    for a in (a_pre, a_reg, a_post):
        a.grid(True, linewidth=0.5, alpha=0.5)
    _legends((a_pre, a_reg, a_post))
    participant = nmpc.metadata.get("participant")
    fig.suptitle(f"Fatigue: {' vs '.join(labels)}" + (f", {participant}" if participant else ""))
    return fig


def plot_contenders(rows: Sequence[Mapping[str, Any]], labels: Sequence[str]) -> Figure:
    """The worst steady-state window of every trial, per protocol and controller (one dot per participant and
    seed, the median as a bar), on a log scale.

    Parameters
    ----------
    rows : sequence of mapping
        One per trial: ``protocol_name``, ``label`` (the controller) and ``ssrms_deg`` (per window) [deg].
    labels : sequence of str
        The controllers, in the order to draw them.

    Returns
    -------
    matplotlib.figure.Figure
        One panel per protocol: SSRMS of the trial's worst window [deg] against the controller.
    """
    protocols = list(dict.fromkeys(r["protocol_name"] for r in rows))
    if not protocols:
        raise InputError("plot_contenders needs at least one row, got none")
    fig = Figure(figsize=(3.0 * len(protocols) + 1.0, 4.0), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(protocols), sharey=True))
    rng = np.random.default_rng(0)  # horizontal jitter of the dots only
    for ax, proto in zip(axes, protocols):
        for i, label in enumerate(labels):
            worst = [
                max(r["ssrms_deg"])
                for r in rows
                if r["protocol_name"] == proto and r["label"] == label and r["ssrms_deg"]
            ]
            if not worst:
                continue
            ax.scatter(i + rng.uniform(-0.15, 0.15, len(worst)), worst, s=10, color=f"C{i}", alpha=0.7)
            ax.hlines(float(np.median(worst)), i - 0.3, i + 0.3, color="black", linewidth=1.5)
        ax.set_yscale("log")
        ax.set_xticks(range(len(labels)), [lab.replace(" NMPC", "\nNMPC") for lab in labels], fontsize=8)
        ax.set_title(proto)
        ax.grid(True, axis="y", linewidth=0.5, alpha=0.5)
    axes[0].set_ylabel("SSRMS of the worst window [deg]")
    return fig


def plot_fatigue_tradeoff(points: Sequence[Mapping[str, Any]]) -> Figure:
    """The fatigue protocol's trade-off: steady-state RMS error against the NT-T integral, the fatigue-aware
    NMPC as a curve over its fatigue weight, the chapter's NMPC and the PID as points.

    Parameters
    ----------
    points : sequence of mapping
        One per point: ``participant_name``, ``label``, ``fatigue_weight`` (None for the points), ``ssrms_deg``
        [deg] and ``ntt_s`` [s] (medians over seeds).

    Returns
    -------
    matplotlib.figure.Figure
        One panel per participant: SSRMS [deg] (log) against NT-T [s]; each weight annotated.
    """
    parts = list(dict.fromkeys(p["participant_name"] for p in points))
    if not parts:
        raise InputError("plot_fatigue_tradeoff needs at least one point, got none")
    fig = Figure(figsize=(3.6 * len(parts) + 0.6, 3.8), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(parts)))
    for ax, part in zip(axes, parts):
        curve = sorted(
            (p for p in points if p["participant_name"] == part and p["fatigue_weight"] is not None),
            key=lambda p: p["fatigue_weight"],
        )
        ax.plot(
            [p["ntt_s"] for p in curve], [p["ssrms_deg"] for p in curve], "o-", color="C2", label="fatigue-aware NMPC"
        )
        for p in curve:
            ax.annotate(
                f"{p['fatigue_weight']:g}",
                (p["ntt_s"], p["ssrms_deg"]),
                textcoords="offset points",
                xytext=(4, -10),
                fontsize=7,
                color="C2",
            )
        for label, marker, color in (("chapter NMPC", "s", "C0"), ("PID", "^", "C3")):
            for p in points:
                if p["participant_name"] == part and p["label"] == label:
                    ax.plot(p["ntt_s"], p["ssrms_deg"], marker, color=color, markersize=8, label=label)
        ax.set_yscale("log")
        ax.set_xlabel("NT-T integral [s]")
        ax.set_title(f"fatigue protocol, {part}")
        ax.grid(True, linewidth=0.5, alpha=0.5)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("SSRMS [deg]")
    return fig


def save_figure(fig: Figure, path_without_suffix: str | Path) -> list[Path]:
    """Write a figure as PNG (150 dpi) and SVG, then close it.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure (from this module or from pyplot).
    path_without_suffix : str or Path
        Target path without suffix; ``".png"`` and ``".svg"`` are appended (a dot in the name is kept, so
        ``"fig4.2"`` gives ``fig4.2.png``). Missing parent folders are created.

    Returns
    -------
    list of Path
        ``[png_path, svg_path]``.

    Notes
    -----
    The output is reproducible: the same figure gives the same bytes (SVG ids are salted deterministically and
    no date is written). Closing releases the figure from pyplot where pyplot manages it; a pyplot-free
    :class:`~matplotlib.figure.Figure` holds no window or global state and needs nothing more.
    """
    base = Path(path_without_suffix)
    base.parent.mkdir(parents=True, exist_ok=True)
    png = base.with_name(base.name + ".png")
    svg = base.with_name(base.name + ".svg")
    with matplotlib.rc_context(_SAVE_RC):
        fig.savefig(png, format="png", dpi=150)
        fig.savefig(svg, format="svg", metadata={"Date": None})
    if getattr(fig.canvas, "manager", None) is not None:  # created by pyplot: only then is pyplot loaded
        import matplotlib.pyplot as plt

        plt.close(fig)
    return [png, svg]
