"""``fesmpc participants``, ``linearize``, ``solve``, ``bench``: the model and the solver."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from ..defaults import DT_S, HORIZON
from .common import dump, report_compilation

__all__ = ["add_commands"]


def _participants(args: argparse.Namespace) -> int:
    from ..model import list_participants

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
        print(dump(rows))
    else:
        print(f"{'name':<8} {'I_thr..I_sat [mA]':<18} {'source'}")
        for p in people:
            s = p.stimulation
            print(f"{p.name:<8} {s.I_thr_mA:>5.1f} .. {s.I_sat_mA:<8.1f} {p.source}")
    return 0


def _linearize(args: argparse.Namespace) -> int:
    import numpy as np

    from ..workflows.queries import linearization

    out = linearization(args.participant, args.angle, args.load_lb)
    if args.json:
        print(dump(out))
    else:
        np.set_printoptions(precision=5, suppress=True)
        A, B, P = (np.array(out[k]) for k in ("A", "B", "P"))
        print(f"participant {out['participant']}, equilibrium at {args.angle:g} deg")
        print(f"a_eq = u_eq = {out['a_eq']:.6f}")
        print(f"A =\n{A}\nB =\n{B}\nP (CARE, Q/R of the participant) =\n{P}")
    report_compilation()
    return 0


def _solve(args: argparse.Namespace) -> int:
    import numpy as np

    from ..workflows.queries import solve_from_rest

    out = solve_from_rest(
        args.participant,
        args.theta0,
        args.ref,
        iterations=args.iterations,
        tol=args.tol,
        step=args.step,
        horizon=args.horizon,
        dt=args.dt,
        terminal_angle_deg=args.terminal_angle,
        load_lb=args.load_lb,
    )
    if args.json:
        print(dump(out))
    else:
        print(
            f"{out['participant']}: from {args.theta0:g} deg (at rest) to {args.ref:g} deg, N = {out['N']}, "
            f"dt = {args.dt} s"
        )
        print(
            f"J = {out['J']:.10g} (from {out['J_initial']:.6g}), {out['iterations']} iterations, "
            f"grad norm {out['grad_norm']:.3g}, {out['status_text']}"
        )
        print("u =", np.array2string(np.array(out["u"]), precision=4, max_line_width=100))
    report_compilation()
    return 0


def _bench(args: argparse.Namespace) -> int:
    from ..bench import BenchConfig, format_table, run_benchmark

    cfg = BenchConfig(steps=args.steps, ipopt=not args.no_ipopt)
    res = run_benchmark(cfg, progress=None if args.json else (lambda s: print(f"... {s}", file=sys.stderr)))
    print(dump(res) if args.json else format_table(res))
    return 0


def add_commands(sub: Any) -> None:
    """``participants``, ``linearize``, ``solve``, ``bench``.

    Parameters
    ----------
    sub : argparse subparsers
        The top parser's subcommands.
    """
    p = sub.add_parser("participants", help="list built-in and user participants")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_participants)

    p = sub.add_parser("linearize", help="equilibrium, linearisation A, B and CARE weight P at an angle")
    p.add_argument("--participant", default="P1", help="built-in name (P1, P2, P3) or path to a .toml file")
    p.add_argument("--angle", type=float, default=40.0, help="knee flexion angle [deg] (default 40)")
    p.add_argument("--load-lb", type=float, default=0.0, help="weight added to the machine arm [lb]")
    p.add_argument("--json", action="store_true", help="print JSON with keys a_eq, u_eq, A, B, P")
    p.set_defaults(func=_linearize)

    p = sub.add_parser("solve", help="solve one open-loop OCP from rest to a reference")
    p.add_argument("--participant", default="P1", help="built-in name or path to a .toml file")
    p.add_argument("--theta0", type=float, default=90.0, help="initial angle, at rest (omega = a = 0) [deg]")
    p.add_argument("--ref", type=float, default=40.0, help="reference angle held over the horizon [deg]")
    p.add_argument("--iterations", type=int, default=None, help="gradient iterations (default 10; with --tol: the cap)")
    p.add_argument("--tol", type=float, default=None, help="iterate until the projected gradient norm <= TOL")
    p.add_argument(
        "--step",
        choices=("adaptive", "bb", "newton"),
        default="adaptive",
        help="step rule (newton: projected Gauss-Newton)",
    )
    p.add_argument("--horizon", type=int, default=HORIZON, help="stages N (default %(default)s)")
    p.add_argument("--dt", type=float, default=DT_S, help="stage length [s] (default %(default)s)")
    p.add_argument(
        "--terminal-angle", type=float, default=None, help="angle of the CARE terminal weight [deg] (default: --ref)"
    )
    p.add_argument("--load-lb", type=float, default=0.0, help="weight added to the machine arm [lb]")
    p.add_argument("--json", action="store_true", help="print JSON (keys J, iterations, grad_norm, u, ...)")
    p.set_defaults(func=_solve)

    p = sub.add_parser("bench", help="time the NMPC step against CasADi + IPOPT")
    p.add_argument("--steps", type=int, default=1200, help="closed-loop control steps (default 1200)")
    p.add_argument("--no-ipopt", action="store_true", help="skip the CasADi + IPOPT comparison")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_bench)
