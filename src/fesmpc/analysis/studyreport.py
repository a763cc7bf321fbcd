"""The summary report of a population study (``report.md`` / ``report.html``), fed the study's rows (plain
dicts, as in ``trials.parquet``): per protocol, the distribution of each metric per controller (box plots and
CDFs), the fraction of participants within the stated tolerances, the worst participants with their sampled
parameters, and the sensitivity of each metric to each sampled parameter (Spearman's rank correlation).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from scipy import stats

from .document import MISSING, Block, Bullets, DocTable, Heading, Paragraph, figure_blocks, fmt_g as _g, write_document
from .figures import save_figure

__all__ = ["write_study_report", "SCALAR_METRICS"]

#: Metrics the report summarises (those a row has).
SCALAR_METRICS: tuple[str, ...] = (
    "ssrms_max_deg",
    "ssrms_mean_deg",
    "transient_rms_max_deg",
    "rms_current_mA",
    "ntt_s",
    "motor_rms_Nm",
    "motor_energy_J",
    "handovers",
    "max_handover_dev_deg",
    "final_fitness",
)
_WORST = 5


def _values(rows: Sequence[Mapping[str, Any]], metric: str) -> np.ndarray:
    return np.array([float(r[metric]) if r.get(metric) is not None else math.nan for r in rows], dtype=float)


def _plots(protocol: str, by_ctrl: dict[str, list], metrics: list[str]) -> Figure:
    fig = Figure(figsize=(4.0 * len(metrics), 6.5), layout="constrained")
    axes = fig.subplots(2, len(metrics), squeeze=False)
    labels = list(by_ctrl)
    for j, m in enumerate(metrics):
        data = [v[np.isfinite(v)] for v in (_values(by_ctrl[c], m) for c in labels)]
        axes[0, j].boxplot(data, tick_labels=labels)
        axes[0, j].set_title(m)
        axes[0, j].tick_params(axis="x", labelrotation=30, labelsize=8)
        for c, v in zip(labels, data):
            if v.size:
                x = np.sort(v)
                axes[1, j].step(x, np.arange(1, x.size + 1) / x.size, where="post", label=c)
        axes[1, j].set_xlabel(m)
        axes[1, j].set_ylabel("fraction of participants")
        axes[1, j].legend(fontsize=7)
    fig.suptitle(f"{protocol}: distributions over the population (box plots, CDFs)")
    return fig


def _tolerance_table(protocol: str, by_ctrl: dict[str, list], tolerances: Mapping[str, float]) -> DocTable:
    cols = ("controller", "trials", "failed") + tuple(f"{m} <= {t:g}" for m, t in tolerances.items())
    rows = []
    for c, rs in by_ctrl.items():
        ok = [r for r in rs if r["status"] == "ok"]
        cells = [c, str(len(rs)), str(len(rs) - len(ok))]
        for m, t in tolerances.items():
            v = _values(ok, m)  # a failed trial (or a NaN metric) is outside the tolerance
            cells.append(f"{100 * np.sum(v <= t) / len(rs):.0f} %" if rs else MISSING)
        rows.append(tuple(cells))
    return DocTable(
        f"{protocol}: fraction of participants within the tolerances (failed trials count as outside)"
        if tolerances
        else f"{protocol}: trials",
        cols,
        tuple(rows),
    )


def _summary_table(protocol: str, by_ctrl: dict[str, list], metrics: list[str]) -> DocTable:
    cols = ["controller"] + [f"{m} median (p90, max)" for m in metrics]
    rows = []
    for c, rs in by_ctrl.items():
        cells = [c]
        for m in metrics:
            v = _values([r for r in rs if r["status"] == "ok"], m)
            v = v[np.isfinite(v)]
            cells.append(f"{np.median(v):.3g} ({np.percentile(v, 90):.3g}, {v.max():.3g})" if v.size else MISSING)
        rows.append(tuple(cells))
    return DocTable(f"{protocol}: metrics per controller", tuple(cols), tuple(rows))


def _worst_table(protocol: str, by_ctrl: dict[str, list], metric: str, params: list[str]) -> DocTable:
    rows = []
    for c, rs in by_ctrl.items():
        ok = [r for r in rs if r["status"] == "ok" and r.get(metric) is not None and math.isfinite(r[metric])]
        for r in sorted(ok, key=lambda r: -r[metric])[:_WORST]:
            rows.append((c, r["member"], _g(r[metric])) + tuple(_g(r.get(p), 4) for p in params))
    return DocTable(
        f"{protocol}: the {_WORST} worst participants per controller by {metric}",
        ("controller", "participant", metric) + tuple(p[2:] for p in params),
        tuple(rows),
    )


def _sensitivity_table(protocol: str, by_ctrl: dict[str, list], metrics: list[str], params: list[str]) -> DocTable:
    rows = []
    for c, rs in by_ctrl.items():
        ok = [r for r in rs if r["status"] == "ok"]
        for m in metrics:
            y = _values(ok, m)
            cells = [c, m]
            for p in params:
                x = _values(ok, p)
                good = np.isfinite(x) & np.isfinite(y)
                if good.sum() >= 3 and np.ptp(x[good]) > 0 and np.ptp(y[good]) > 0:
                    cells.append(f"{stats.spearmanr(x[good], y[good]).statistic:+.2f}")
                else:
                    cells.append(MISSING)
            rows.append(tuple(cells))
    return DocTable(
        f"{protocol}: Spearman rank correlation of each metric with each sampled parameter",
        ("controller", "metric") + tuple(p[2:] for p in params),
        tuple(rows),
    )


def write_study_report(
    out_dir: str | Path,
    rows: Sequence[Mapping[str, Any]],
    *,
    title: str,
    summary: Sequence[str] = (),
    tolerances: Mapping[str, float] | None = None,
) -> tuple[Path, Path]:
    """Write the study's summary report.

    Parameters
    ----------
    out_dir : str or Path
        The study folder (``report.md``, ``report.html``, ``figures/``).
    rows : sequence of mapping
        The trials' rows (``protocol``, ``controller``, ``member``, ``status``, ``p_<name>`` sampled values,
        metrics).
    title : str
        The report's title.
    summary : sequence of str
        Facts listed under the title.
    tolerances : mapping, optional
        Metric name to tolerance for the "fraction within" table.
    """
    out = Path(out_dir)
    tolerances = dict(tolerances or {})
    params = sorted({k for r in rows for k in r if k.startswith("p_")})
    blocks: list[Block] = [Heading(1, title), Bullets(tuple(summary))]
    failed = [r for r in rows if r["status"] != "ok"]
    figures: dict[str, Sequence[Path]] = {}
    for protocol in dict.fromkeys(r["protocol"] for r in rows):
        prs = [r for r in rows if r["protocol"] == protocol]
        by_ctrl: dict[str, list] = {}
        for r in prs:
            by_ctrl.setdefault(r["controller"], []).append(r)
        metrics = [
            m
            for m in SCALAR_METRICS
            if any(r.get(m) is not None and math.isfinite(float(r[m])) for r in prs if r["status"] == "ok")
        ]
        name = Path(protocol).stem
        blocks += [Heading(2, f"Protocol {name}"), _tolerance_table(name, by_ctrl, tolerances)]
        if metrics:
            blocks.append(_summary_table(name, by_ctrl, metrics))
            figures[f"{name}: distributions per controller"] = save_figure(
                _plots(name, by_ctrl, metrics), out / "figures" / f"distributions_{name}"
            )
            worst_by = "ssrms_max_deg" if "ssrms_max_deg" in metrics else metrics[0]
            blocks.append(_worst_table(name, by_ctrl, worst_by, params))
            if params:
                blocks.append(_sensitivity_table(name, by_ctrl, metrics, params))
    if failed:
        blocks += [
            Heading(2, "Failed trials"),
            Paragraph(f"{len(failed)} trial(s) raised; each is one row with its error:"),
            Bullets(
                tuple(
                    f"{r['member']} / {Path(r['protocol']).stem} / {r['controller']}: {r['error']}" for r in failed[:20]
                )
            ),
        ]
    blocks += figure_blocks(figures, out)
    return write_document(out, blocks)
