"""The ``fesmpc`` command line: a thin layer over the Python API.

Angles on the command line are in degrees. Heavy modules (numba, the kernels) are imported only by the
subcommands that need them, so ``fesmpc --help`` and ``fesmpc --version`` never compile anything.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Callable, Sequence

from ._version import __version__

__all__ = ["main", "build_parser"]


class CLIError(Exception):
    """A user-facing error: printed without a traceback, exit code 2."""


def _dump(obj: Any) -> str:
    return json.dumps(obj, indent=2, allow_nan=False)


def _report_compilation() -> None:
    """Tell the user when kernels were compiled in this run (the first after install) rather than loaded."""
    from .kernel_cache import compiled_this_run

    names = compiled_this_run()
    if names:
        print(
            f"note: compiled {len(names)} numba kernel(s) on this first run; they are cached on disk, "
            "so later runs start fast",
            file=sys.stderr,
        )


# ----------------------------------------------------------------------------------- participants
def _cmd_participants(args: argparse.Namespace) -> int:
    from .model import list_participants

    people = list_participants()
    if args.json:
        rows = [
            {
                "name": p.name,
                "source": p.source,
                "description": p.description,
                "I_thr_mA": p.stimulation.I_thr_mA,
                "I_sat_mA": p.stimulation.I_sat_mA,
                "I_max_mA": p.stimulation.I_max_mA,
                "mass_kg": p.params.m,
                "Fmax_N": p.params.Fmax,
            }
            for p in people
        ]
        print(_dump(rows))
    else:
        print(f"{'name':<8} {'I_thr..I_sat [mA]':<18} {'source'}")
        for p in people:
            s = p.stimulation
            print(f"{p.name:<8} {s.I_thr_mA:>5.1f} .. {s.I_sat_mA:<8.1f} {p.source}")
    return 0


# ----------------------------------------------------------------------------------- linearize
def _cmd_linearize(args: argparse.Namespace) -> int:
    import numpy as np

    from .model import KneeModel, LB_TO_KG, load_participant

    part = load_participant(args.participant)
    params = part.params.with_load(args.load_lb * LB_TO_KG) if args.load_lb else part.params
    model = KneeModel(params)
    theta = np.deg2rad(args.angle)
    lin = model.linearize(theta)
    P = model.terminal_weight(theta, part.Q, part.R)
    out = {
        "participant": part.name,
        "angle_deg": args.angle,
        "a_eq": lin.a_eq,
        "u_eq": lin.u_eq,
        "A": lin.A.tolist(),
        "B": lin.B.tolist(),
        "P": P.tolist(),
    }
    if args.json:
        print(_dump(out))
    else:
        np.set_printoptions(precision=5, suppress=True)
        print(f"participant {part.name}, equilibrium at {args.angle:g} deg")
        print(f"a_eq = u_eq = {lin.a_eq:.6f}")
        print(f"A =\n{lin.A}\nB =\n{lin.B}\nP (CARE, Q/R of the participant) =\n{P}")
    _report_compilation()
    return 0


# ----------------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``fesmpc`` (angles in degrees)."""
    parser = argparse.ArgumentParser(
        prog="fesmpc",
        description="Nonlinear MPC of functional electrical stimulation for knee-angle control. "
        "Angles on the command line are knee flexion in degrees (0 = full extension, ~90 = hanging).",
    )
    parser.add_argument("--version", action="version", version=f"fesmpc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("participants", help="list built-in and user participants")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_cmd_participants)

    p = sub.add_parser("linearize", help="equilibrium, linearisation A, B and CARE weight P at an angle")
    p.add_argument("--participant", default="P1", help="built-in name (P1, P2, P3) or path to a .toml file")
    p.add_argument("--angle", type=float, default=40.0, help="knee flexion angle [deg] (default 40)")
    p.add_argument("--load-lb", type=float, default=0.0, help="weight added to the machine arm [lb]")
    p.add_argument("--json", action="store_true", help="print JSON with keys a_eq, u_eq, A, B, P")
    p.set_defaults(func=_cmd_linearize)

    for register in _EXTRA_COMMANDS:
        register(sub)
    return parser


#: Registration functions of further subcommands (filled below by the modules that define them).
_EXTRA_COMMANDS: list[Callable[[Any], None]] = []


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``fesmpc`` command."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args))
    except CLIError as err:
        print(f"fesmpc {args.command}: error: {err}", file=sys.stderr)
        return 2
    except ValueError as err:  # invalid user input: participant/protocol files, unreachable angles, ...
        print(f"fesmpc {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"fesmpc {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
