"""Figures and reports of trial results (numpy and matplotlib only; no controller code).

Figures are pyplot-free :class:`matplotlib.figure.Figure` objects; importing this package selects no backend.
"""

from __future__ import annotations

from .figures import PLANT_LABELS, plot_comparison, plot_fatigue, plot_trial, save_figure
from .report import MISSING, tables, write_report

__all__ = [
    # figures
    "PLANT_LABELS",
    "plot_trial",
    "plot_comparison",
    "plot_fatigue",
    "save_figure",
    # report
    "MISSING",
    "tables",
    "write_report",
]
