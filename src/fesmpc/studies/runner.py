"""Running a study's trials: in this process, on local worker processes, or on a Dask cluster; each row stored
as its trial completes, the trials already done skipped.

- ``workers=1`` (and no scheduler): one after the other in this process;
- ``workers=N``: N local processes (``spawn``; one per core by default), BLAS threads pinned to 1, each trial
  under the study's ``trial_timeout_s`` (a hung trial is a failed row, its worker replaced);
- ``scheduler="tcp://HOST:PORT"``: an existing Dask cluster (``distributed``). :func:`~fesmpc.studies.trial.
  run_trial` goes to the workers by reference (they import ``fesmpc``), each trial a task; start the workers
  with one thread each and BLAS pinned, e.g. ``OMP_NUM_THREADS=1 dask worker tcp://HOST:PORT --nthreads 1``.

A trial that raises is a failed row (:func:`~fesmpc.studies.trial.run_trial` never raises); a worker that dies
loses only its trial in flight, which a rerun runs.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Generator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..extras import require
from .pool import TimedPool
from .store import ResultStore
from .study import Study, TrialSpec
from .trial import failed_row, run_trial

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


def _sequential(todo: list[TrialSpec]) -> Generator[dict[str, Any], None, None]:
    for spec in todo:
        yield run_trial(_payload(spec))


def _lost(key: str, detail: str) -> dict[str, Any]:
    """A trial whose worker died: no row (a rerun runs it), only the news."""
    return {"key": key, "lost": detail}


def _local(todo: list[TrialSpec], workers: int, timeout_s: float | None) -> Generator[dict[str, Any], None, None]:
    """The trials on ``workers`` spawned processes (:class:`~fesmpc.studies.pool.TimedPool`), BLAS pinned in
    them: a trial past ``timeout_s`` is a failed row that says so, its worker killed and replaced; one whose
    worker died is lost (a rerun runs it)."""
    env = {n: os.environ.get(n) for n in _BLAS}
    pin_blas_threads()  # inherited by every worker spawned, the replacements too
    try:
        for out in TimedPool(run_trial, workers, timeout_s).run([_payload(s) for s in todo]):
            if out.problem == "timeout":
                yield failed_row(out.payload, f"TrialTimeout: {out.detail}")
            elif out.problem:
                yield _lost(out.payload["key"], out.detail)
            else:
                assert out.row is not None
                yield out.row
    finally:
        for n, v in env.items():  # the caller's environment as it was
            if v is None:
                os.environ.pop(n, None)
            else:
                os.environ[n] = v


def _dask(todo: list[TrialSpec], scheduler: str) -> Generator[dict[str, Any], None, None]:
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
                yield _lost(spec.key, f"{type(err).__name__}: {err}")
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
    trial_timeout_s: float | None = None,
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
    trial_timeout_s : float, optional
        Longest time one trial may run on a local worker [s] (default: the study's ``trial_timeout_s``); a
        trial past it is a failed row (``TrialTimeout``) and its worker is replaced. A study in this process
        (one worker) or on Dask runs without it.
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
        timeout = study.trial_timeout_s if trial_timeout_s is None else trial_timeout_s
        rows, mode = _local(todo, n_workers, timeout), f"{n_workers} local workers"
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
        rows.close()  # the generator ends now (its local workers killed), not when it is collected
        path = store.compact(order=keys)  # also on Ctrl-C: what completed is kept
    return StudyRun(len(specs), len(specs) - len(todo), ran, failed, time.perf_counter() - t0, lost, path, mode)
