"""``fesmpc run``, ``monitor``, ``log show|convert``, and the listing of ``rig-sim`` and ``device-sim``: a
session and what it leaves behind."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from ..experiments.config import RunConfig
from ..runtime.rig_choice import RigFileChoice
from ..workflows.session import SessionJob, SessionOutcome
from .common import add_options, config_from, dump, quiet_device_libraries, report_compilation, say
from .operator import TerminalOperator

__all__ = ["add_commands", "print_outcome"]


def _run(args: argparse.Namespace) -> int:
    from ..workflows.session import run_job

    cfg = config_from(args, RunConfig, args.run_fields)  # every option checked, the rig file read and validated
    job = config_from(args, SessionJob, args.job_fields)
    if isinstance(cfg.rig_choice, RigFileChoice):
        quiet_device_libraries()
    operator = TerminalOperator() if cfg.on_rig else None
    outcome = run_job(
        cfg,
        job,
        operator=operator,
        report=lambda line: say("run", line),
        present=lambda o: print_outcome(o, cfg, json_out=args.json),
    )
    return outcome.exit_code


def print_outcome(outcome: SessionOutcome, cfg: RunConfig, *, json_out: bool) -> None:
    """What ``fesmpc run`` prints of a session: the metrics (JSON or text), where the result went, real-time
    figures, and why it stopped early.

    Parameters
    ----------
    outcome : SessionOutcome
        How the session ended.
    cfg : RunConfig
        The trial.
    json_out : bool
        Print the metrics as JSON.
    """
    if outcome.result is None:
        say("run", f"{outcome.stop_reason} (stimulation is off)")
        return
    result = outcome.result
    if json_out:
        print(dump(result.metrics.to_dict()))
    else:
        m, meta = result.metrics, result.metadata
        ctrl = meta.get("controller", cfg.controller)  # "open-loop" for an identification test
        print(f"{cfg.protocol} | participant {cfg.participant} | plant {cfg.plant} | controller {ctrl}")
        print("transient RMS [deg]:", ", ".join(f"{v:.3f}" for v in m.transient_rms_deg) or "-")
        print("steady-state RMS [deg]:", ", ".join(f"{v:.3f}" for v in m.ssrms_deg) or "-")
        print(f"RMS current [mA]: {m.rms_current_mA:.2f}")
        if m.ntt_s is not None:
            print(f"peak isometric torque [N m]: {m.peak_torque_Nm:.2f}   NT-T integral [s]: {m.ntt_s:.2f}")
        st = m.step_time_us
        print(
            f"controller time per step [us]: mean {st['mean']:.1f}, median {st['median']:.1f}, "
            f"p99 {st['p99']:.1f}, max {st['max']:.1f}" + (" (chapter: 2000 us average)" if ctrl == "nmpc" else "")
        )
        if outcome.out is not None:
            print(f"results written to {outcome.out}")
        timing = meta.get("timing", {})
        if meta.get("realtime"):
            print(
                f"real time: {int(timing.get('overruns', 0))} missed deadlines, lateness p99 "
                f"{timing.get('lateness_p99_ms', float('nan')):.3f} ms"
            )
        if outcome.stop_reason != "completed":
            print(f"session stopped early: {outcome.stop_reason}")
    report_compilation()
    sys.stdout.flush()


def _monitor(args: argparse.Namespace) -> int:
    from ..workflows.session import replay

    done = replay(
        args.replay,
        listen=args.listen,
        speed=args.speed,
        linger_s=args.linger,
        wait_for_page=not args.no_wait,
        report=lambda line: say("monitor", line),
    )
    return 0 if done else 130


def _log(args: argparse.Namespace) -> int:
    from ..runtime.log import log_to_result, read_log

    if args.log_command == "show":
        info = read_log(args.path).overview()
        if args.json:
            print(dump(info))
        else:
            for k, v in info.items():
                print(f"{k:>12}: {v}")
        return 0
    log_to_result(args.path, args.out, overwrite=args.overwrite)
    print(f"result folder written to {args.out}")
    return 0


def add_commands(sub: Any) -> None:
    """``run``, ``monitor``, ``log show|convert``, and ``rig-sim`` / ``device-sim`` (listed for ``--help``).

    Parameters
    ----------
    sub : argparse subparsers
        The top parser's subcommands.
    """
    p = sub.add_parser("run", help="run one protocol (in simulation, on a network rig or on hardware)")
    run_fields = add_options(p, RunConfig, positional=("protocol",))
    job_fields = add_options(p, SessionJob)
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.set_defaults(func=_run, run_fields=run_fields, job_fields=job_fields)

    p = sub.add_parser("monitor", help="replay a session log on the live monitor's page")
    p.add_argument("--replay", required=True, metavar="LOG", help="session log (JSON lines, from fesmpc run --log)")
    p.add_argument("--speed", type=float, default=1.0, help="x real time (default 1; up to 1000)")
    p.add_argument(
        "--listen",
        default="127.0.0.1:8765",
        metavar="[HOST:]PORT",
        help="where the page is served (default 127.0.0.1:8765; any other host needs the printed token)",
    )
    p.add_argument(
        "--linger",
        type=float,
        default=300.0,
        metavar="S",
        help="keep the page up S seconds after the replay (default 300; Ctrl-C closes it sooner)",
    )
    p.add_argument("--no-wait", action="store_true", help="start at once (default: when the first page connects)")
    p.set_defaults(func=_monitor)

    p = sub.add_parser("log", help="inspect or convert a session log")
    logsub = p.add_subparsers(dest="log_command", metavar="ACTION", required=True)
    q = logsub.add_parser("show", help="summarise a log: samples, duration, events, overruns")
    q.add_argument("path", help="log file")
    q.add_argument("--json", action="store_true", help="print JSON (keys samples, duration_s, events, overruns)")
    q.set_defaults(func=_log)
    q = logsub.add_parser("convert", help="write the result folder (time series, metadata, metrics) of a log")
    q.add_argument("path", help="log file")
    q.add_argument("--out", required=True, help="result folder")
    q.add_argument("--overwrite", action="store_true", help="allow a non-empty --out folder")
    q.set_defaults(func=_log)

    # listed for --help only: main() hands `fesmpc rig-sim ...` and `fesmpc device-sim ...` to their own parsers
    # before this parser runs (argparse cannot pass options through a subcommand untouched)
    p = sub.add_parser(
        "rig-sim", help="the simulated leg in its own process, behind the UDP rig protocol", add_help=False
    )
    p.add_argument("rest", nargs=argparse.REMAINDER, help="options of the rig simulator (--listen HOST:PORT ...)")
    p = sub.add_parser(
        "device-sim",
        help="emulated stimulator and serial encoder on ptys, coupled through the simulated leg; prints a rig file",
        add_help=False,
    )
    p.add_argument("rest", nargs=argparse.REMAINDER, help="options (--participant, --stimulator rehastim2|p24, ...)")
