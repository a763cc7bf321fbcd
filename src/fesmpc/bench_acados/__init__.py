"""The acados peer of the NMPC benchmark: SQP-RTI and 2-iteration SQP (C, HPIPM, Gauss–Newton) on the same OCP.

fesmpc's OCP (:mod:`fesmpc.control.reference_nlp`, ``docs/nmpc.md``) as an acados OCP (:mod:`.ocp`: the Heun
map as discrete dynamics, the cost as nonlinear least squares, the references as stage parameters), solved by
acados at every control step of the benchmark's closed loop (:func:`acados_loop`, called by
:mod:`fesmpc.bench`).

Modes (:class:`AcadosSettings`): ``"rti"`` (``SQP_RTI``: one Gauss–Newton SQP iteration, one HPIPM QP, per
control step), ``"sqp2"`` (``SQP``, at most 2 iterations per step) and ``"sqp"`` (``SQP`` to convergence, for
the tests). Each control step is one call into C (:class:`AcadosNMPC`; the C source in :mod:`.codegen`'s
templates), so the time per step is acados' and not that of a Python wrapper's setters. Code generation goes
to ``fesmpc.model.kernels.cache_dir() / "acados" / <problem hash>`` (:mod:`.build`; never the working
directory); a second construction of the same problem loads the built library.

Modules: :mod:`.settings` (the settings and a solve's result), :mod:`.environment` (locating the
``comma-deps-acados`` wheel, :func:`acados_status`), :mod:`.quiet` (silencing acados' C output), :mod:`.lock`
(the build's file lock), :mod:`.codegen` (the C control step's templates), :mod:`.ocp` (the acados OCP),
:mod:`.build` (the cached build), :mod:`.solver` (:class:`AcadosNMPC`), :mod:`.loop` (:func:`acados_loop`),
:mod:`.cli` (``python -m fesmpc.bench_acados [--check]``: :func:`check`, :func:`main`).

Importing this package imports neither acados nor CasADi nor numba: they are imported where a function needs
them.

Installing the peer
-------------------
One command, run from the repository root, which leaves the IPOPT oracle working (:data:`INSTALL_COMMAND`)::

    python tools/install_acados.py

It runs ``pip install comma-deps-acados``, then restores CasADi (with IPOPT) at the version installed before
(the wheel writes a slimmed CasADi without the IPOPT plugin over it), then ``python -m fesmpc.bench_acados
--check`` in a fresh interpreter. The package itself installs nothing. Nothing needs exporting
(:mod:`.environment` points acados at the wheel); a C compiler (``cc``) and ``make`` are needed when a solver
is built. ``pip uninstall comma-deps-acados`` deletes CasADi's files too, after which ``pip install
--force-reinstall --no-deps casadi`` restores CasADi. There is deliberately no ``fesmpc[acados]`` extra: pip
may install the wheel after CasADi, and the IPOPT oracle would then be gone.
"""

from .cli import check, main
from .environment import INSTALL_COMMAND, acados_status
from .loop import acados_loop
from .settings import MODES, AcadosSettings, AcadosSolution
from .solver import AcadosNMPC

__all__ = [
    # settings and results
    "MODES",
    "AcadosSettings",
    "AcadosSolution",
    # environment
    "INSTALL_COMMAND",
    "acados_status",
    # the controller and the benchmark's loop
    "AcadosNMPC",
    "acados_loop",
    # command line
    "check",
    "main",
]
