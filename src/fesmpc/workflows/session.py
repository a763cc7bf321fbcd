"""``fesmpc run``'s job around one trial: where its result goes, and the live monitor's life.

:class:`SessionJob` declares the job's options once (like :class:`~fesmpc.experiments.config.RunConfig` for
the trial). :func:`run_job` checks everything first (the trial's configuration, the job's options, the result
folder, the monitor's address), starts the monitor, runs the trial (which asks the experimenter last, where
it asks at all), saves the result folder, and offers it on the monitor's page for ``monitor_linger`` seconds.
An emergency stop is recovered from the session's log: the folder holds what the log holds up to the stop,
and the monitor offers it too, except after a SIGTERM (the process was told to end: it ends).
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import InputError
from ..experiments.config import RunConfig
from ..experiments.idprotocols import IdentificationProtocol
from ..experiments.operator import Operator
from ..options import check_options, documented, flag, number, option, optional, text
from ..results import TrialResult, check_output_dir, prepare_output_dir
from ..runtime.stops import EmergencyStop, StopCause

if TYPE_CHECKING:
    from ..runtime.monitor import MonitorServer

__all__ = ["SessionJob", "SessionOutcome", "run_job", "save_result", "replay"]


@documented
@dataclass(frozen=True)
class SessionJob:
    """What ``fesmpc run`` does around the trial: the result folder and the live monitor."""

    out: str | None = option(None, "write time series, metadata, summary and figure here", optional(text()))
    overwrite: bool = option(False, "allow a non-empty --out folder", flag())
    monitor: str | None = option(
        None,
        "serve a live page of the session with a STOP button (host default 127.0.0.1: this machine only; any "
        "other address prints a token that every connection needs)",
        optional(text()),
        metavar="[HOST:]PORT",
    )
    monitor_linger: float = option(
        300.0,
        "with --monitor: after the session, keep its page and the result folder's download up for S seconds "
        "(0: close at once; Ctrl-C closes it sooner)",
        number(0.0, must="must be a number of seconds >= 0"),
        metavar="S",
    )

    def __post_init__(self) -> None:
        check_options(self)


@dataclass
class SessionOutcome:
    """How a job ended.

    Attributes
    ----------
    result : TrialResult or None
        The trial (None after an emergency stop: its folder was made from the log).
    stop_reason : str
        ``"completed"`` or why the session stopped.
    exit_code : int
        0 completed, 3 stopped early (the supervisor, a device), 143 an emergency stop.
    out : Path or None
        The result folder written, if any.
    stop_cause : StopCause or None
        What stopped the session from outside (an emergency stop), None otherwise.
    """

    result: TrialResult | None
    stop_reason: str
    exit_code: int
    out: Path | None
    stop_cause: StopCause | None = None


def save_result(result: TrialResult, folder: Path) -> None:
    """The result folder of ``fesmpc run --out``: time series, metadata, summary and the figure.

    Parameters
    ----------
    result : TrialResult
        The trial.
    folder : Path
        Where (replaced).
    """
    from ..analysis.figures import plot_trial, save_figure

    result.save(folder, overwrite=True)
    save_figure(plot_trial(result), folder / "figure")


def _monitor(cfg: RunConfig, job: SessionJob, report: Callable[[str], None]) -> MonitorServer | None:
    """The live monitor the job asks for (not started yet), its options checked."""
    if job.monitor is None:
        return None
    from ..experiments.run import resolve
    from ..runtime.monitor import MonitorConfig, MonitorServer

    config = MonitorConfig.from_address(job.monitor)
    if isinstance(resolve(cfg)[1], IdentificationProtocol):
        raise InputError(
            "the live monitor does not show identification tests yet (each test's folder holds its data); "
            "leave out --monitor"
        )
    return MonitorServer(config, report=report)


def run_job(
    cfg: RunConfig,
    job: SessionJob,
    *,
    operator: Operator | None = None,
    report: Callable[[str], None] = lambda line: None,
    present: Callable[[SessionOutcome], None] = lambda outcome: None,
) -> SessionOutcome:
    """Run the trial of ``cfg`` as ``job`` says: check everything, then monitor, run, save and offer.

    Parameters
    ----------
    cfg : RunConfig
        The trial.
    job : SessionJob
        Its result folder and monitor.
    operator : Operator, optional
        The experimenter, for an identification test on a rig (asked after every check).
    report : callable
        Receives the job's lines for the operator (the monitor's address, the linger).
    present : callable
        Called with the outcome as soon as the trial ended and was saved, before the monitor offers the folder
        for its linger (the command line prints the metrics then).

    Raises
    ------
    KeyboardInterrupt
        Ctrl-C, after stimulation was set to zero.
    """
    monitor = _monitor(cfg, job, report)
    if job.out is not None:
        check_output_dir(job.out, overwrite=job.overwrite)
    if monitor is None:
        outcome = _run(cfg, job, operator)
        present(outcome)
        return outcome
    with tempfile.TemporaryDirectory(prefix="fesmpc-monitor-") as tmp:
        if cfg.log is None:  # a stopped session's result folder is made from its log
            cfg = cfg.replace(log=str(Path(tmp) / "session.jsonl"))
        try:
            monitor.start()
            report(
                f"live monitor at {monitor.url}"
                + (" (connections without this token are refused)" if monitor.token else " (this machine only)")
            )
            outcome = _run(cfg, job, operator, monitor, Path(tmp))
            folder = outcome.out or Path(tmp) / "result"
            if outcome.result is not None and outcome.out is None:
                save_result(outcome.result, folder)
            present(outcome)
            if outcome.stop_cause is StopCause.SIGTERM:
                monitor.end(outcome.stop_reason, folder, [cfg.log] if cfg.log else [])  # told to end: it goes too
            else:
                _offer(monitor, job, outcome.stop_reason, folder, cfg.log, report)
            return outcome
        finally:
            monitor.shutdown()


def _run(
    cfg: RunConfig,
    job: SessionJob,
    operator: Operator | None,
    monitor: MonitorServer | None = None,
    tmp: Path | None = None,
) -> SessionOutcome:
    """Run the trial and save it; an emergency stop becomes an outcome, its folder made from the log."""
    from ..experiments.run import run  # looked up at the call (tests replace it)

    try:
        result = run(cfg, operator=operator, monitor=monitor)
    except EmergencyStop as err:
        folder = None
        if cfg.log is not None and tmp is not None:
            from ..runtime.log import log_to_result

            folder = tmp / "result"
            log_to_result(cfg.log, folder)  # what the log holds up to the stop
        return SessionOutcome(None, f"emergency stop: {err}", 143, folder, err.cause)
    out = None
    if job.out is not None:
        out = prepare_output_dir(job.out, overwrite=job.overwrite)
        save_result(result, out)
    stop = str(result.metadata.get("stop_reason", "completed"))
    return SessionOutcome(result, stop, 0 if stop == "completed" else 3, out)


def _offer(
    monitor: MonitorServer,
    job: SessionJob,
    reason: str,
    folder: Path,
    log: str | None,
    report: Callable[[str], None],
) -> None:
    """The session is over: the monitor's page offers the result folder (and the log) until the linger ends."""
    monitor.end(reason, folder, [log] if log else [])
    if job.monitor_linger > 0:
        report(
            f"the session ended ({reason}); its result folder is offered on the monitor's page for "
            f"{job.monitor_linger:g} s (Ctrl-C closes it)"
        )
        monitor.linger(job.monitor_linger)


def replay(
    log_path: str,
    *,
    listen: str = "127.0.0.1:8765",
    speed: float = 1.0,
    linger_s: float = 300.0,
    wait_for_page: bool = True,
    report: Callable[[str], None] = lambda line: None,
) -> bool:
    """``fesmpc monitor --replay``: play a session log on the live monitor's page at its recorded pace, offer
    its result folder, and keep the page up for ``linger_s``.

    Parameters
    ----------
    log_path : str
        The session log (read and checked before anything listens).
    listen : str
        Where the page is served, ``[HOST:]PORT``.
    speed : float
        Times real time.
    linger_s : float
        How long the page stays up after the replay [s] (Ctrl-C closes it sooner).
    wait_for_page : bool
        Start when the first page connects (else at once).
    report : callable
        Receives the lines for the operator.

    Returns
    -------
    bool
        False if Ctrl-C came before a page connected (nothing was replayed).
    """
    from ..runtime.log import log_to_result, read_log
    from ..runtime.monitor import MonitorConfig, MonitorServer
    from ..runtime.replay import check_speed, replay_log

    check_speed(speed)
    if not (isinstance(linger_s, int | float) and math.isfinite(linger_s) and linger_s >= 0):
        raise InputError(f"--linger must be a number of seconds >= 0, got {linger_s!r}")
    config = MonitorConfig.from_address(listen)
    log = read_log(log_path)  # a missing or broken log is said before anything listens
    with MonitorServer(config, report=report) as mon:
        report(f"replay of {log_path} at {mon.url}")
        if wait_for_page:
            report("the replay starts when a page connects (Ctrl-C quits)")
            if not mon.wait_for_page():
                return False
        replay_log(log, mon, speed=speed)
        stop = log.overview()["stop_reason"]
        with tempfile.TemporaryDirectory(prefix="fesmpc-replay-") as tmp:
            folder = Path(tmp) / "result"
            log_to_result(log_path, folder)
            mon.end(f"replay of {Path(log_path).name} ended (the session: {stop})", folder, [log_path])
        report(
            f"replay ended ({len(log.series)} samples)"
            + (f"; the page stays up for {linger_s:g} s (Ctrl-C closes it)" if linger_s > 0 else "")
        )
        mon.linger(linger_s)
    return True
