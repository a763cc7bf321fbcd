"""Building an acados solver once per problem: generated into the cache folder, compiled, loaded.

Code generation goes to ``fesmpc.model.kernels.cache_dir() / "acados" / <problem hash>`` (never the working
directory); the hash covers the versions of fesmpc, CasADi and the acados wheel, the problem's numbers, the
settings, the Heun map's expression and the C templates. A second construction of the same problem loads the
built library; two processes building the same one wait for each other (:class:`.lock.FileLock`).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .._version import __version__
from ..errors import FesmpcError
from .codegen import templates_text, write_step_sources
from .environment import WHEEL, setup_environment
from .lock import FileLock
from .ocp import NP, OcpProblem, acados_ocp, heun_text

__all__ = ["BuiltSolver", "versions", "solver_name", "build_solver"]


@dataclass(frozen=True)
class BuiltSolver:
    """A loaded acados solver and where it was built.

    Attributes
    ----------
    solver : acados_template.AcadosOcpSolver
        The solver (its ``shared_lib`` holds the C control step).
    directory : Path
        The generated code and the solver library.
    name : str
        acados' model name, ``fesmpc_<hash>`` (the prefix of the library's functions).
    """

    solver: Any
    directory: Path
    name: str


def versions() -> dict[str, str]:
    """The versions the generated code depends on.

    Returns
    -------
    dict of str to str
        ``fesmpc``, ``casadi`` and the acados wheel to their versions (``"none"`` where not installed).
    """
    from importlib import metadata

    out = {"fesmpc": __version__}
    for dist in ("casadi", WHEEL):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "none"
    return out


def solver_name(problem: OcpProblem) -> str:
    """acados' model name of ``problem``: ``fesmpc_`` and 16 hex digits of the hash of all it depends on.

    Parameters
    ----------
    problem : OcpProblem
        The instance.

    Returns
    -------
    str
        The name (also the folder of its code in the cache).
    """
    s = problem.settings
    key = {
        "versions": versions(),
        "N": problem.N,
        "dt": problem.dt,
        "Q": problem.Q.tolist(),
        "R": problem.R,
        "P": problem.P.tolist(),
        "u_max": problem.u_max,
        "settings": [s.mode, s.sqp_iterations, s.tol, s.qp_solver, s.hpipm_mode, s.qp_iter_max],
        "heun": heun_text(problem.heun),
        "c": templates_text(),
    }
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    return f"fesmpc_{digest}"


def _generate(problem: OcpProblem, name: str, directory: Path, solver_class: Any, verbose: bool) -> None:
    """Generate acados' code and the C control step into a fresh ``directory``, and compile the library.

    Parameters
    ----------
    problem : OcpProblem
        The instance.
    name : str
        Its :func:`solver_name`.
    directory : Path
        The folder (emptied first).
    solver_class : type
        ``acados_template.AcadosOcpSolver``.
    verbose : bool
        Show code generation's and the build's output.

    Raises
    ------
    FesmpcError
        If the solver library does not build.
    """
    if directory.exists():
        shutil.rmtree(directory)
    directory.mkdir(parents=True)
    ocp = acados_ocp(problem, name, directory)
    cwd = os.getcwd()
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out if not verbose else sys.stdout):
            solver_class.generate(ocp, json_file=str(directory / "acados_ocp.json"))
    finally:
        os.chdir(cwd)
    write_step_sources(directory, name, problem.N, NP, problem.settings.mode)
    res = subprocess.run(["make", "ocp_shared_lib"], cwd=directory, capture_output=not verbose, text=True, check=False)
    lib = directory / f"libacados_ocp_solver_{name}.so"
    if res.returncode != 0 or not lib.exists():
        tail = ((res.stdout or "") + (res.stderr or ""))[-2000:]  # the compiler's error last
        raise FesmpcError(
            f"acados' generated solver did not build in {directory} (make exited "
            f"{res.returncode}); a C compiler (cc) and make are needed:\n{tail}"
        )


def build_solver(problem: OcpProblem, root: Path, verbose: bool = False) -> BuiltSolver:
    """The solver of ``problem``, built into ``root / <name>`` unless it is there already, and loaded.

    Parameters
    ----------
    problem : OcpProblem
        The instance.
    root : Path
        The cache folder of acados solvers.
    verbose : bool
        Show code generation's and the build's output.

    Returns
    -------
    BuiltSolver
        The loaded solver, its folder and name.

    Raises
    ------
    FesmpcError
        If the solver library does not build.
    """
    name = solver_name(problem)
    directory = root / name
    json_file = directory / "acados_ocp.json"
    done = directory / "built.ok"
    setup_environment()
    with contextlib.redirect_stdout(io.StringIO()):
        from acados.acados_template import AcadosOcpSolver
    with FileLock(root / f"{name}.lock"):
        if not done.exists():
            _generate(problem, name, directory, AcadosOcpSolver, verbose)
            done.write_text(name)
        cwd = os.getcwd()
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                solver = AcadosOcpSolver(None, json_file=str(json_file), generate=False, build=False)
        finally:
            os.chdir(cwd)
    return BuiltSolver(solver=solver, directory=directory, name=name)
