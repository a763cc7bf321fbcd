"""``fesmpc reproduce`` and ``fesmpc study``: the chapter's experiments, and population studies."""

from __future__ import annotations

import argparse
from typing import Any

from ..errors import InputError
from .common import dump, report_compilation

__all__ = ["add_commands"]


def _reproduce(args: argparse.Namespace) -> int:
    from ..workflows.compare import ComparisonConfig
    from ..workflows.hybrid import HybridConfig
    from ..workflows.reproduce import ReproduceConfig, reproduce

    participants = tuple(args.participants.split(","))
    observers = None
    if args.observers:
        if args.seeds < 1 or args.jobs < 1:
            raise InputError(f"--seeds and --jobs must be >= 1, got {args.seeds} and {args.jobs}")
        observers = ComparisonConfig(
            participants=participants,
            seeds=tuple(range(args.seeds)),
            iterations=args.iterations,
            jobs=args.jobs,
            example_participant=participants[min(1, len(participants) - 1)],
        )
    hybrid = None
    if args.hybrid:
        if args.jobs < 1:
            raise InputError(f"--jobs must be >= 1, got {args.jobs}")
        hybrid = HybridConfig(
            participants=participants,
            iterations=args.iterations,
            seed=args.seed,
            jobs=args.jobs,
            example_participant=participants[0],
        )
    cfg = ReproduceConfig(
        participants=participants,
        iterations=args.iterations,
        seed=args.seed,
        overwrite=args.overwrite,
        observers=observers,
        hybrid=hybrid,
    )
    paths = reproduce(args.out, cfg, progress=not args.no_progress)
    print(f"report: {paths['report_md']}\n        {paths['report_html']}")
    report_compilation()
    return 0


def _study(args: argparse.Namespace) -> int:
    if args.example:
        from ..studies import EXAMPLE

        print(EXAMPLE, end="")
        return 0
    if not args.study or not args.out:
        raise InputError("give a study file and --out DIR (or --example to print one to start from)")
    from ..workflows.study import study

    o = study(args.study, args.out, workers=args.workers, scheduler=args.scheduler, progress=not args.no_progress)
    run = o["run"]
    if args.json:
        print(
            dump(
                {
                    "total": run.total,
                    "ran": run.ran,
                    "skipped": run.skipped,
                    "failed": run.failed,
                    "lost": run.lost,
                    "elapsed_s": run.elapsed_s,
                    "mode": run.mode,
                    "trials": str(run.trials_path),
                    "report": [str(o["report_md"]), str(o["report_html"])],
                }
            )
        )
    else:
        print(
            f"{run.total} trials: {run.ran} run ({run.mode}, {run.elapsed_s:.1f} s), {run.skipped} already done, "
            f"{run.failed} failed now"
            + (f", {run.lost} lost with their worker (rerun to complete)" if run.lost else "")
            + f"\nrows: {run.trials_path}\nreport: {o['report_md']}\n        {o['report_html']}"
        )
    report_compilation()
    return 0


def add_commands(sub: Any) -> None:
    """``reproduce``, ``study``.

    Parameters
    ----------
    sub : argparse subparsers
        The top parser's subcommands.
    """
    p = sub.add_parser("reproduce", help="run the chapter's experiments and write report.md / report.html")
    p.add_argument("--out", default="results", help="output folder (default: results)")
    p.add_argument("--participants", default="P1,P2,P3", help="comma-separated participants (default P1,P2,P3)")
    p.add_argument("--iterations", type=int, default=5, help="NMPC gradient iterations per step (default 5)")
    p.add_argument("--seed", type=int, default=0, help="seed of the virtual participants")
    p.add_argument("--overwrite", action="store_true", help="allow a non-empty --out folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--observers",
        action="store_true",
        help="also compare the chapter's NMPC, the offset-free and fatigue-aware NMPC and the PID on the "
        "virtual participant over --seeds seeds, with the fatigue trade-off (a section after the "
        "chapter's; several minutes)",
    )
    p.add_argument(
        "--hybrid",
        action="store_true",
        help="also run the hybrid machine (FES + knee motor) on protocol hybrid: stimulation alone, switching "
        "with a PID and an NMPC, the hybrid NMPC and its motor-weight trade-off (a section after the chapter's; "
        "several minutes)",
    )
    p.add_argument("--seeds", type=int, default=10, help="with --observers: seeds 0..N-1 (default 10)")
    p.add_argument("--jobs", type=int, default=2, help="with --observers or --hybrid: worker processes (default 2)")
    p.set_defaults(func=_reproduce)

    p = sub.add_parser("study", help="a population study: many virtual participants, local processes or Dask")
    p.add_argument("study", nargs="?", help="study file (.toml)")
    p.add_argument("--out", default=None, help="output folder (a rerun on it resumes)")
    p.add_argument("--workers", type=int, default=None, help="local worker processes (default: one per core)")
    p.add_argument("--scheduler", default=None, help="tcp://HOST:PORT of a Dask scheduler")
    p.add_argument("--example", action="store_true", help="print a small example study and exit")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the run's summary as JSON")
    p.set_defaults(func=_study)
