"""``fesmpc study``: run a population study (local processes by default, or a Dask cluster) with a progress bar,
then write its summary report."""

from __future__ import annotations

import signal
import threading
from pathlib import Path
from typing import Any

from tqdm import tqdm

from ..analysis.studyreport import write_study_report
from ..studies import ResultStore, StudyRun, load_study, run_study

__all__ = ["study", "StudyOutcome"]


def _interrupt(signum: int, frame: Any) -> None:
    """SIGTERM as Ctrl-C: the workers are stopped and what completed is stored."""
    raise KeyboardInterrupt


class StudyOutcome(dict):
    """``run`` (:class:`~fesmpc.studies.runner.StudyRun`), ``report_md``, ``report_html``, ``out``."""


def study(
    path: str, out: str | Path, *, workers: int | None = None, scheduler: str | None = None, progress: bool = True
) -> StudyOutcome:
    """Run (or resume) the study of file ``path`` into ``out`` and write its report.

    Parameters
    ----------
    path : str
        The study file.
    out : str or Path
        Output folder: ``trials.parquet``, ``timing.parquet``, ``series/``, ``report.md`` / ``report.html``.
    workers : int, optional
        Local worker processes (default one per core; 1: this process).
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a Dask scheduler.
    progress : bool
        Show a progress bar (trials/s and the time left).
    """
    st = load_study(path)
    out = Path(out)
    keys = [t.key for t in st.trials()]
    done = len(ResultStore(out).done_keys() & set(keys)) if out.is_dir() else 0
    bar = tqdm(total=len(keys), initial=done, desc=f"fesmpc study {st.name}", unit="trial", disable=not progress)
    failed = [0]

    def on_row(row: dict[str, Any], done: int, total_: int) -> None:
        failed[0] += row["status"] != "ok"
        bar.update(1)
        bar.set_postfix_str(f"{failed[0]} failed" if failed[0] else "")

    previous = (
        signal.signal(signal.SIGTERM, _interrupt) if threading.current_thread() is threading.main_thread() else None
    )
    try:
        run: StudyRun = run_study(st, out, workers=workers, scheduler=scheduler, on_row=on_row)
    finally:
        bar.close()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    rows = ResultStore(out).rows(keys)
    summary = [
        f"study file: {path}; population {st.population.name} ({st.population.size} participants, "
        f"seed {st.population.seed}); plant {st.plant}; controller model {st.model}",
        f"{run.total} trials: {run.ran} run now ({run.mode}), {run.skipped} done before, "
        f"{sum(r['status'] != 'ok' for r in rows)} failed in all"
        + (f", {run.lost} lost with their worker (rerun to complete)" if run.lost else ""),
        f"rows: {run.trials_path}",
    ]
    md, html = write_study_report(out, rows, title=f"Study {st.name}", summary=summary, tolerances=st.tolerances)
    return StudyOutcome(run=run, report_md=md, report_html=html, out=out)
