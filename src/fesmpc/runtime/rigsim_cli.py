"""The command of the simulated rig: ``fesmpc rig-sim`` / ``python -m fesmpc.runtime.rigsim`` runs a
:class:`~fesmpc.runtime.rigsim.RigSimServer` as a process (:func:`rig_sim_main`, re-exported by
:mod:`fesmpc.runtime.rigsim`).

Its options, the ``--listen`` address, the incident lines on stderr, the signals that stop it (SIGTERM,
SIGINT) and what it prints: ``rig-sim listening on HOST:PORT`` when ready, ``rig-sim stats {json}`` at the
end. Only the standard library is used besides the server; there is no global mutable state.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys

from ..defaults import DT_S
from ..priority import request_realtime
from .addresses import _format_addr, _split_host_port

__all__ = ["rig_sim_main"]


def _parse_listen(text: str) -> tuple[str, int]:
    """``(host, port)`` of ``--listen`` (port 0 allowed)."""
    return _split_host_port(text, allow_port_zero=True, form="HOST:PORT (e.g. 127.0.0.1:5005, [::1]:0)")


def _argument_parser() -> argparse.ArgumentParser:
    """The options of ``fesmpc rig-sim``."""
    ap = argparse.ArgumentParser(
        prog="fesmpc rig-sim",
        description="Simulated leg-extension rig speaking the fesmpc UDP rig protocol (docs/rig-protocol.md).",
    )
    ap.add_argument(
        "--listen",
        default="127.0.0.1:5005",
        metavar="HOST:PORT",
        help="address to listen on (port 0: any free port; default %(default)s)",
    )
    ap.add_argument("--participant", default="P1", help="built-in participant or a participant file")
    ap.add_argument("--plant", choices=("exact", "virtual"), default="exact")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dt", type=float, default=DT_S, help="tick period [s] (default %(default)s)")
    ap.add_argument(
        "--watchdog-s",
        type=float,
        default=0.1,
        help="stimulation off after this long without commands [s] (default %(default)s)",
    )
    ap.add_argument("--session-timeout-s", type=float, default=5.0)
    ap.add_argument("--duration-s", type=float, default=None, help="stop after this long [s]")
    ap.add_argument("--load-kg", type=float, default=0.0, help="added load on the arm [kg]")
    ap.add_argument("--fatigue", action="store_true", help="fatigue at the full rate")
    ap.add_argument(
        "--motor",
        action="store_true",
        help="the leg has the participant's knee motor (protocol version 2: a session may command its torque)",
    )
    ap.add_argument("--lock-deg", type=float, default=None, help="lock the arm at this flexion [deg]")
    ap.add_argument("--quiet", action="store_true", help="no incident lines on stderr")
    ap.add_argument("--trace", default=None, help="write the stimulation applied at every tick to this CSV file")
    ap.add_argument(
        "--realtime-priority",
        action="store_true",
        help="tick under SCHED_FIFO with locked memory where allowed (what was not granted is said)",
    )
    return ap


def _log_line(text: str) -> None:
    """An incident line of the rig-sim on stderr."""
    print(f"rig-sim: {text}", file=sys.stderr, flush=True)


def rig_sim_main(argv: list[str] | None = None) -> int:
    """``fesmpc rig-sim`` / ``python -m fesmpc.runtime.rigsim``: a simulated rig on UDP.

    Prints ``rig-sim listening on HOST:PORT`` (the real port for port 0) when ready, runs until SIGTERM /
    SIGINT or ``--duration-s``, then prints ``rig-sim stats {json}``; exit status 0 (2 for bad arguments).

    Parameters
    ----------
    argv : list of str, optional
        The command-line arguments after the program name [strings] (default: ``sys.argv[1:]``).
    """
    from .rigsim import RigSimServer  # not at the top: rigsim imports this module (its re-export)

    ap = _argument_parser()
    args = ap.parse_args(argv)
    try:
        host, port = _parse_listen(args.listen)
    except ValueError as err:
        ap.error(f"--listen: {err}")
    try:
        server = RigSimServer(
            args.participant,
            host=host,
            port=port,
            plant_kind=args.plant,
            dt=args.dt,
            watchdog_s=args.watchdog_s,
            seed=args.seed,
            m_load=args.load_kg,
            fatigue=args.fatigue,
            locked_angle=None if args.lock_deg is None else math.radians(args.lock_deg),
            session_timeout_s=args.session_timeout_s,
            log=None if args.quiet else _log_line,
            trace=args.trace,
            motor=args.motor,
        )
    except (ValueError, OSError) as err:
        print(f"rig-sim: error: {err}", file=sys.stderr)
        return 2 if isinstance(err, ValueError) else 1
    previous = {s: signal.signal(s, lambda *_: server.stop()) for s in (signal.SIGTERM, signal.SIGINT)}
    grant = None
    if args.realtime_priority:
        grant = request_realtime()
        for problem in grant.problems:
            print(f"rig-sim: real-time priority: {problem}", file=sys.stderr)
    try:
        print(f"rig-sim listening on {_format_addr(server.address)}", flush=True)
        server._say(
            f"participant {server.participant.name}, plant {args.plant}, dt {server.dt:g} s, "
            f"watchdog {server.watchdog_s:g} s, u_max {server.u_max:g}"
        )
        stats = server.serve(args.duration_s)
        if grant is not None:
            stats["realtime_priority"] = grant.to_dict()
    finally:
        if grant is not None:
            grant.release()
        server.close()
        for s, h in previous.items():
            signal.signal(s, h)
    print(f"rig-sim stats {json.dumps(stats)}", flush=True)
    return 0
