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
from collections.abc import Callable, Iterator
from concurrent.futures import BrokenExecutor, ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..extras import require
from .store import ResultStore
from .study import Study, TrialSpec
from .trial import run_trial

__all__ = ["StudyRun", "run_study", "pin_blas_threads"]

_BLAS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")


def pin_blas_threads() -> None:
    """One BLAS thread in the processes started from here (this process's environment, which the local workers
    inherit: each worker runs one trial at a time)."""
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
    lost : int
        Trials whose worker died (no row: a rerun runs them).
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
    lost: int
    trials_path: Path
    mode: str


def _payload(spec: TrialSpec) -> dict[str, Any]:
    return {"key": spec.key, **spec.fields}


def _sequential(todo: list[TrialSpec]) -> Iterator[dict[str, Any]]:
    for spec in todo:
        yield run_trial(_payload(spec))


def _exit_with_parent(ppid: int) -> None:
    """Worker initializer: end this worker when the study's process is gone (killed), not orphan it."""
    import threading

    def watch() -> None:
        while os.getppid() == ppid:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def _lost(spec: TrialSpec, err: BaseException) -> dict[str, Any]:
    """A trial whose worker died: no row (a rerun runs it), only the news."""
    return {"key": spec.key, "lost": f"{type(err).__name__}: {err}"}


def _local(todo: list[TrialSpec], workers: int) -> Iterator[dict[str, Any]]:
    env = {n: os.environ.get(n) for n in _BLAS}
    pin_blas_threads()  # inherited by the spawned workers
    try:
        pool = ProcessPoolExecutor(
            max_workers=workers, mp_context=get_context("spawn"), initializer=_exit_with_parent, initargs=(os.getpid(),)
        )
    finally:
        for n, v in env.items():  # the caller's environment as it was
            if v is None:
                os.environ.pop(n, None)
            else:
                os.environ[n] = v
    with pool:
        futures = {pool.submit(run_trial, _payload(s)): s for s in todo}
        try:
            for f in as_completed(futures):
                try:
                    yield f.result()
                except BrokenExecutor as err:  # a dead worker process (run_trial itself never raises)
                    yield _lost(futures[f], err)
        finally:
            for f in futures:
                f.cancel()


def _dask(todo: list[TrialSpec], scheduler: str) -> Iterator[dict[str, Any]]:
    distributed = require("distributed", "study", "a study on a Dask cluster (--scheduler)")
    Client, dask_completed = distributed.Client, distributed.as_completed
    try:
        client = Client(scheduler, timeout=10)
    except (OSError, TimeoutError) as err:
        raise InputError(f"cannot reach the Dask scheduler at {scheduler}: {err}") from None
    try:
        threads = client.nthreads()
        many = {w: n for w, n in threads.items() if n != 1}
        if many:
            raise InputError(
                f"the Dask workers at {scheduler} must run one trial at a time (one thread each); "
                f"{', '.join(f'{w} has {n}' for w, n in many.items())}: start them with --nthreads 1 "
                "(and OMP_NUM_THREADS=1)"
            )
        if not threads:
            raise InputError(f"the Dask scheduler at {scheduler} has no workers")
        futures = {client.submit(run_trial, _payload(s), key=f"fesmpc-trial-{s.key}", pure=False): s for s in todo}
        for f in dask_completed(list(futures)):
            spec = futures.pop(f)
            try:
                yield f.result()
            except Exception as err:  # noqa: BLE001 - not a safety guard (a simulation): a killed Dask worker, which distributed reports with several types (KilledWorker, CommClosedError...); run_trial itself never raises
                yield _lost(spec, err)
            finally:
                f.release()  # the driver holds no finished results: memory stays flat
    finally:
        client.close()


def run_study(
    study: Study,
    out: str | Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    on_row: Callable[[dict[str, Any], int, int], None] | None = None,
) -> StudyRun:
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
    out = Path(out).resolve()  # absolute: the workers may run elsewhere
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} exists and is not a folder")
    store = ResultStore(out)
    specs = study.trials(series_dir=str(out / "series"))
    store.claim(study.identity(specs), study.name)
    keys = [s.key for s in specs]
    done = set(store.done_keys()) & set(keys)
    todo = [s for s in specs if s.key not in done]
    n_workers = workers or os.cpu_count() or 1
    if scheduler:
        rows, mode = _dask(todo, scheduler), scheduler
    elif n_workers == 1 or len(todo) <= 1:
        rows, mode = _sequential(todo), "single process"
    else:
        rows, mode = _local(todo, n_workers), f"{n_workers} local workers"
    t0 = time.perf_counter()
    ran = failed = lost = 0
    try:
        for row in rows:
            if "lost" in row:
                lost += 1
                continue
            store.add(row)
            ran += 1
            failed += row["status"] != "ok"
            if on_row is not None:
                on_row(row, len(done) + ran, len(specs))
    finally:
        path = store.compact(order=keys)  # also on Ctrl-C: what completed is kept
    return StudyRun(len(specs), len(specs) - len(todo), ran, failed, time.perf_counter() - t0, lost, path, mode)
