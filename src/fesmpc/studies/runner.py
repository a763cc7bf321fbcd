"""Running a study's trials: in this process, on local worker processes, or on a Dask cluster; each row stored
as its trial completes, the trials already done skipped.

- ``workers=1`` (and no scheduler): one after the other in this process;
- ``workers=N``: a pool of N local processes (``spawn``; one per core by default), BLAS threads pinned to 1;
- ``scheduler="tcp://HOST:PORT"``: an existing Dask cluster (``distributed``). :func:`~fesmpc.studies.trial.
  run_trial` goes to the workers by reference (they import ``fesmpc``), each trial a task; start the workers
  with one thread each and BLAS pinned, e.g. ``OMP_NUM_THREADS=1 dask worker tcp://HOST:PORT --nthreads 1``.

A trial that raises is a failed row (:func:`~fesmpc.studies.trial.run_trial` never raises); a worker that dies
loses only its trial in flight, which a rerun runs.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Callable, Iterator

from ..errors import InputError
from .store import ResultStore
from .study import Study, TrialSpec
from .trial import run_trial

__all__ = ["StudyRun", "run_study", "pin_blas_threads"]

_BLAS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")


def pin_blas_threads() -> None:
    """One BLAS thread in the worker processes started from here (each worker is one trial at a time)."""
    for name in _BLAS:
        os.environ[name] = "1"


@dataclass(frozen=True)
class StudyRun:
    """What one run of a study did.

    Attributes
    ----------
    total : int
        Trials in the study.
    skipped : int
        Trials already done (by an earlier run), not run again.
    ran : int
        Trials run now.
    failed : int
        Failed rows among them.
    elapsed_s : float
        Wall time [s].
    trials_path : Path
        ``trials.parquet``.
    mode : str
        ``single process``, ``N local workers`` or the scheduler's address.
    """

    total: int
    skipped: int
    ran: int
    failed: int
    elapsed_s: float
    trials_path: Path
    mode: str


def _payload(spec: TrialSpec) -> dict[str, Any]:
    return {"key": spec.key, **spec.fields}


def _sequential(todo: list[TrialSpec]) -> Iterator[dict[str, Any]]:
    for spec in todo:
        yield run_trial(_payload(spec))


def _local(todo: list[TrialSpec], workers: int) -> Iterator[dict[str, Any]]:
    pin_blas_threads()
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(run_trial, _payload(s)) for s in todo]
        try:
            for f in as_completed(futures):
                yield f.result()
        finally:
            for f in futures:
                f.cancel()


def _dask(todo: list[TrialSpec], scheduler: str) -> Iterator[dict[str, Any]]:
    try:
        from distributed import Client, as_completed as dask_completed
    except ImportError as err:
        raise InputError("--scheduler needs Dask's distributed: pip install \"fesmpc[dask]\"") from err
    try:
        client = Client(scheduler, timeout=10)
    except (OSError, TimeoutError) as err:
        raise InputError(f"cannot reach the Dask scheduler at {scheduler}: {err}") from None
    try:
        threads = client.nthreads()
        many = {w: n for w, n in threads.items() if n != 1}
        if many:
            raise InputError(f"the Dask workers at {scheduler} must run one trial at a time (one thread each); "
                             f"{', '.join(f'{w} has {n}' for w, n in many.items())}: start them with --nthreads 1 "
                             "(and OMP_NUM_THREADS=1)")
        if not threads:
            raise InputError(f"the Dask scheduler at {scheduler} has no workers")
        futures = [client.submit(run_trial, _payload(s), key=f"fesmpc-trial-{s.key}", pure=False) for s in todo]
        for f in dask_completed(futures):
            yield f.result()
    finally:
        client.close()


def run_study(study: Study, out: str | Path, *, workers: int | None = None, scheduler: str | None = None,
              on_row: Callable[[dict[str, Any], int, int], None] | None = None) -> StudyRun:
    """Run the trials of ``study`` not yet in ``out`` and store every row as it completes.

    Parameters
    ----------
    study : Study
        What to run.
    out : str or Path
        The study's folder (rows, series, report); a rerun on the same folder resumes.
    workers : int, optional
        Local worker processes (default: one per core); 1 runs in this process.
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a Dask scheduler (then ``workers`` is ignored).
    on_row : callable, optional
        Called as ``on_row(row, done, total)`` after each stored row (progress).
    """
    if workers is not None and not (isinstance(workers, int) and workers >= 1):
        raise InputError(f"`workers` must be a positive integer, got {workers!r}")
    out = Path(out)
    store = ResultStore(out)
    specs = study.trials(series_dir=str(out / "series"))
    done = store.done_keys()
    todo = [s for s in specs if s.key not in done]
    n_workers = workers or os.cpu_count() or 1
    if scheduler:
        rows, mode = _dask(todo, scheduler), scheduler
    elif n_workers == 1 or len(todo) <= 1:
        rows, mode = _sequential(todo), "single process"
    else:
        rows, mode = _local(todo, n_workers), f"{n_workers} local workers"
    t0 = time.perf_counter()
    ran = failed = 0
    for row in rows:
        store.add(row)
        ran += 1
        failed += row["status"] != "ok"
        if on_row is not None:
            on_row(row, len(done) + ran, len(specs))
    path = store.compact(order=[s.key for s in specs])
    return StudyRun(len(specs), len(specs) - len(todo), ran, failed, time.perf_counter() - t0, path, mode)
