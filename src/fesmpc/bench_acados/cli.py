"""``python -m fesmpc.bench_acados [--check]``: whether the acados peer can run here, and whether it solves.

Installing is not done here: :data:`~fesmpc.bench_acados.environment.INSTALL_COMMAND` (a script outside the
package) installs the peer and then runs ``--check``.
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
from collections.abc import Sequence

import numpy as np

from ..errors import FesmpcError
from ..model import KneeModel
from .environment import INSTALL_COMMAND, acados_status
from .solver import AcadosNMPC

__all__ = ["check", "main"]

_DESCRIPTION = (
    "The acados peer of the NMPC benchmark: SQP-RTI and 2-iteration SQP (C, HPIPM, Gauss–Newton) on the same OCP."
)


def check(horizon: int = 10) -> list[str]:
    """Check that acados builds and solves a small instance of the OCP, and that IPOPT solves it too.

    Parameters
    ----------
    horizon : int
        Stages of the check's problem [-].

    Returns
    -------
    list of str
        The problems found (empty when both work).
    """
    from ..control.reference_nlp import IpoptOCP
    from ..model import load_participant

    problems = []
    part = load_participant("P1")
    model = KneeModel(part.params)
    P = model.terminal_weight(math.radians(40.0), part.Q, part.R)
    x0 = np.array([model.rest_angle, 0.0, 0.0])
    theta = math.radians(40.0)
    a_eq = model.equilibrium(theta)[0]
    xdes = np.tile([theta, 0.0, a_eq], (horizon + 1, 1))
    udes = np.full(horizon + 1, a_eq)
    J_ipopt = math.nan
    try:
        sol = IpoptOCP(model, N=horizon, dt=0.01, Q=part.Q, R=part.R, P=P).solve(x0, xdes, udes)
        if not sol.success:
            problems.append(f"IPOPT did not converge: {sol.status}")
        J_ipopt = sol.J
        print(f"IPOPT: {sol.status}, J = {sol.J:.10g}")
    except (ImportError, OSError, RuntimeError) as err:  # CasADi missing, its IPOPT plugin missing or failing
        problems.append(
            f"IPOPT does not run ({type(err).__name__}: {err}); restore CasADi with "
            "`pip install --force-reinstall --no-deps casadi`"
        )
    reason = acados_status()
    if reason is not None:
        problems.append(reason)
    else:
        try:
            ctrl = AcadosNMPC(part, model, horizon=horizon, P=P, u_max=1.0, mode="sqp")
            sol_a = ctrl.solve(x0, xdes, udes)
            print(f"acados: status {sol_a.status}, J = {sol_a.J:.10g} ({ctrl.directory})")
            if sol_a.status != 0:
                problems.append(f"acados' SQP did not converge (status {sol_a.status})")
            if math.isfinite(J_ipopt) and abs(sol_a.J - J_ipopt) > 1e-6 * max(1.0, abs(J_ipopt)):
                problems.append(f"acados' optimum J = {sol_a.J} differs from IPOPT's {J_ipopt}")
        except (ImportError, OSError, RuntimeError, subprocess.SubprocessError) as err:  # building or loading it
            problems.append(f"acados does not run ({type(err).__name__}: {err})")
    return problems


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m fesmpc.bench_acados [--check]``: report whether the acados peer can run, or check it.

    Without arguments, prints acados' status (:func:`~fesmpc.bench_acados.acados_status`); with ``--check``,
    runs :func:`check`. It installs nothing: ``python tools/install_acados.py`` does.

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit code: 0 when it works, 1 otherwise.
    """
    parser = argparse.ArgumentParser(
        prog="python -m fesmpc.bench_acados",
        description=_DESCRIPTION,
        epilog=f"To install the peer beside the IPOPT oracle, run `{INSTALL_COMMAND}` from the repository root.",
    )
    parser.add_argument("--check", action="store_true", help="check that acados and IPOPT solve the OCP")
    args = parser.parse_args(argv)
    try:
        if args.check:
            problems = check()
            for p in problems:
                print(f"problem: {p}", file=sys.stderr)
            return 1 if problems else 0
        reason = acados_status()
        print("acados peer: ready" if reason is None else f"acados peer: {reason}")
        return 0 if reason is None else 1
    except FesmpcError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
