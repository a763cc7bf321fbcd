"""Figures and reports of trial results (numpy and matplotlib only; no controller code).

Figures are pyplot-free :class:`matplotlib.figure.Figure` objects; importing this package selects no backend.
:mod:`~fesmpc.analysis.tables` computes the numbers the report's tables hold, :mod:`~fesmpc.analysis.sections`
lays them out as tables and findings (plain data), :mod:`~fesmpc.analysis.report` prints them as Markdown and
HTML. Here ``tables`` is that module's function :func:`~fesmpc.analysis.tables.tables`; the layout's names import
as ``from fesmpc.analysis.sections import report_data, Table``.
"""

from __future__ import annotations

from .figures import PLANT_LABELS, plot_comparison, plot_fatigue, plot_trial, save_figure
from .report import MISSING, write_report
from .sections import report_data
from .tables import tables

__all__ = [
    # figures
    "PLANT_LABELS",
    "plot_trial",
    "plot_comparison",
    "plot_fatigue",
    "save_figure",
    # table data
    "tables",
    "report_data",
    # report
    "MISSING",
    "write_report",
]
