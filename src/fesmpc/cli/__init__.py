"""The ``fesmpc`` command line: a thin layer over the Python API, one module per group of commands.

Angles on the command line are in degrees. Heavy modules (numba, the kernels) are imported only by the
subcommands that need them, so ``fesmpc --help`` and ``fesmpc --version`` never compile anything. A session's
options are built from the declarations of :class:`~fesmpc.experiments.config.RunConfig` and
:class:`~fesmpc.workflows.session.SessionJob` (one help text each).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from .._version import __version__
from ..devices.base import DeviceError
from ..errors import FesmpcError
from . import devices, identification, model, session, studies

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``fesmpc`` (angles in degrees)."""
    parser = argparse.ArgumentParser(
        prog="fesmpc",
        description="Nonlinear MPC of functional electrical stimulation for knee-angle control. "
        "Angles on the command line are knee flexion in degrees (0 = full extension, ~90 = hanging).",
    )
    parser.add_argument("--version", action="version", version=f"fesmpc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    model.add_commands(sub)
    session.add_commands(sub)
    devices.add_commands(sub)
    studies.add_commands(sub)
    identification.add_commands(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``fesmpc`` command.

    Parameters
    ----------
    argv : sequence of str, optional
        The arguments after the program name (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit code: 0 success, 2 bad input (an error fesmpc raises on purpose: a file, a setting, a path, an
        unreachable rig, a missing extra), 3 a session that stopped early or a device that failed, 130 Ctrl-C,
        143 an emergency stop. Any other exception is a bug and propagates with its traceback.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["rig-sim"]:  # its own option parser (a separate program in spirit)
        from ..runtime.rigsim import rig_sim_main

        return rig_sim_main(argv[1:])
    if argv[:1] == ["device-sim"]:
        from ..devices.emulators.device_sim import device_sim_main

        return device_sim_main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    if "func" not in vars(args):
        parser.print_help()
        return 0
    try:
        return int(args.func(args))
    except DeviceError as err:  # a device that failed (silent, refusing, unplugged): not the user's input
        print(f"fesmpc {args.command}: device error: {err}; stimulation is off", file=sys.stderr)
        return 3
    except FesmpcError as err:  # bad input, an unreachable rig, a missing extra: the message names what
        print(f"fesmpc {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"fesmpc {args.command}: interrupted; stimulation is off", file=sys.stderr)
        return 130
