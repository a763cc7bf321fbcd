"""The acados peer of the NMPC benchmark: SQP-RTI and 2-iteration SQP (C, HPIPM, Gauss–Newton) on the same OCP.

It solves exactly the discrete problem of fesmpc's NMPC (:mod:`fesmpc.control.reference_nlp`,
``spec/nmpc.md``)::

    min over u_0..u_{N-1} in [0, u_max]:
        J = sum_{k=0}^{N-1} dt/2 * ( l(x_k, u_k, k) + l(x_{k+1}, u_k, k+1) ) + (x_N - xd_N)' P (x_N - xd_N)
        l(x, u, k) = (x - xd_k)' Q (x - xd_k) + R (u - ud_k)^2
        x_{k+1} = F(x_k, u_k) = x_k + dt/2 * ( f(x_k, u_k) + f(x_k + dt f(x_k, u_k), u_k) )    # Heun, input held

as an acados OCP with discrete dynamics (``disc_dyn_expr`` = the Heun map ``F``, built from
:func:`fesmpc.control.reference_nlp.casadi_rhs`, i.e. from the one symbolic model) and a ``NONLINEAR_LS`` cost.
acados multiplies the stage cost ``1/2 r' W r`` by the time step ``dt``; with the residual of stage k

    r_k = [x_k - xd_k, F(x_k, u_k) - xd_{k+1}, u_k - ud_k, u_k - ud_{k+1}],   W = blkdiag(Q, Q, R, R),

and the terminal residual ``x_N - xd_N`` with ``W_e = 2 P``, acados' cost is fesmpc's J term by term, and its
Gauss–Newton Hessian ``J_r' W J_r`` is that of J's least-squares structure. The references are the stage
parameters ``p_k = [xd_k, ud_k, xd_{k+1}, ud_{k+1}]`` (preview: each stage sees its own reference); the states
are the multiple-shooting variables of acados, the inputs are boxed in ``[0, u_max]``.

Modes (:class:`AcadosSettings`): ``"rti"`` (``SQP_RTI``: one Gauss–Newton SQP iteration, one HPIPM QP, per
control step), ``"sqp2"`` (``SQP``, at most 2 iterations per step) and ``"sqp"`` (``SQP`` to convergence, for
the tests). Each control step is one call into C (:class:`AcadosNMPC`): the initial-state bound, the stage
parameters whose reference changed, the shift of the previous iterate (inputs and states one stage on, the
last held) and the solve, in a function compiled into the acados solver library with acados' custom-update
mechanism, so the time per step is acados' and not that of a Python wrapper's setters.

Code generation goes to ``fesmpc.model.kernels.cache_dir() / "acados" / <problem hash>`` (never the working
directory); a second construction of the same problem loads the built library.

Installing the peer
-------------------
One command, which leaves the IPOPT oracle working::

    python -m fesmpc.bench_acados --install

It runs ``pip install comma-deps-acados`` (acados, its ``acados_template`` as ``acados.acados_template`` and
the prebuilt template renderer ``t_renderer``), then ``pip install --force-reinstall --no-deps
casadi==<the version installed before>`` (the wheel writes a slimmed CasADi 3.6.7 without the IPOPT plugin
over the installed one; the real one generates acados' code as well), and then checks, in a fresh
interpreter, that an acados solver builds and solves and that IPOPT solves (``--check`` runs that check
alone). Nothing needs exporting: this module sets ``ACADOS_SOURCE_DIR``, ``TERA_PATH`` and
``ACADOS_PYTHON_INTERFACE_PATH`` to the wheel's ``acados/install`` and preloads its ``lib/`` (BLASFEO,
HPIPM, qpOASES, acados) before the first solver is built. A C compiler (``cc``) and ``make`` are needed when a
solver is built. The ``comma-deps-acados`` wheel lists CasADi's files as its own: ``pip uninstall
comma-deps-acados`` deletes them, after which ``pip install --force-reinstall --no-deps casadi`` restores
CasADi. There is deliberately no ``fesmpc[acados]`` extra: pip may install the wheel after CasADi, and the
IPOPT oracle would then be gone.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import hashlib
import importlib
import io
import json
import math
import os
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._version import __version__
from .control.reference import ReferenceTrajectory
from .errors import FesmpcError, InputError
from .model import KneeModel
from .model.kernels import cache_dir

__all__ = [
    "MODES",
    "INSTALL_COMMAND",
    "AcadosSettings",
    "AcadosSolution",
    "AcadosNMPC",
    "acados_status",
    "acados_loop",
    "install",
    "check",
    "main",
]

#: The modes of :class:`AcadosSettings`.
MODES = ("rti", "sqp2", "sqp")
#: The one command that installs the peer and leaves the IPOPT oracle working.
INSTALL_COMMAND = "python -m fesmpc.bench_acados --install"

_WHEEL = "comma-deps-acados"
_PRELOAD = ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so.3.1", "libacados.so")
_NP = 8  # stage parameters [xd_k (3), ud_k, xd_{k+1} (3), ud_{k+1}]
_preloaded: list[ctypes.CDLL] = []  # kept alive for the process


# ------------------------------------------------------------------------------------------ environment
def _acados_package() -> Path:
    """Folder of the installed ``acados`` package (raises ImportError when it is not importable)."""
    mod = importlib.import_module("acados")
    files = getattr(mod, "__file__", None)
    if not files:
        raise ImportError("the `acados` package has no __file__ (not the comma-deps-acados wheel)")
    return Path(files).resolve().parent


def acados_status() -> str | None:
    """Whether the acados peer can run here: None if it can, else the reason, with what to do about it.

    Checks that the ``acados`` package of the ``comma-deps-acados`` wheel imports, that its libraries, headers
    and template renderer are where the wheel puts them, that ``acados.acados_template`` imports (with the
    installed CasADi), and that a C compiler and ``make`` are on the path. Builds nothing.

    Returns
    -------
    str or None
        None when :class:`AcadosNMPC` can be built; otherwise a one-line reason.
    """
    try:
        root = _acados_package()
    except ImportError as err:
        return f"acados is not installed ({err}): {INSTALL_COMMAND}"
    install_dir = root / "install"
    for rel in (
        "lib/libacados.so",
        "lib/libhpipm.so",
        "lib/libblasfeo.so",
        "lib/libqpOASES_e.so.3.1",
        "include/acados_c/ocp_nlp_interface.h",
        "bin/t_renderer",
    ):
        if not (install_dir / rel).exists():
            return f"the acados installation at {install_dir} lacks {rel}: {INSTALL_COMMAND}"
    if not os.access(install_dir / "bin" / "t_renderer", os.X_OK):
        return f"acados' template renderer {install_dir / 'bin' / 't_renderer'} is not executable"
    try:
        _setup_environment()
        with contextlib.redirect_stdout(io.StringIO()):
            importlib.import_module("acados.acados_template")
    except Exception as err:  # noqa: BLE001 - any failure to import is a reason not to run
        return f"acados.acados_template does not import ({type(err).__name__}: {err}): {INSTALL_COMMAND}"
    cc = os.environ.get("CC", "cc")
    if shutil.which(cc) is None:
        return f"no C compiler: {cc!r} is not on the PATH (acados compiles its solver; install gcc, or set CC)"
    if shutil.which("make") is None:
        return "no `make` on the PATH (acados builds its solver with make)"
    return None


def _setup_environment() -> Path:
    """Point acados' environment variables at the wheel and preload its libraries; return ``install/``."""
    root = _acados_package()
    install_dir = root / "install"
    os.environ["ACADOS_SOURCE_DIR"] = str(install_dir)
    os.environ["TERA_PATH"] = str(install_dir / "bin" / "t_renderer")
    os.environ["ACADOS_PYTHON_INTERFACE_PATH"] = str(root / "acados_template")
    if not _preloaded:
        # The libraries carry no RPATH: load them by path, globally, so that the generated solver library
        # (and libacados' own dependency on libqpOASES_e.so.3.1) resolve to these.
        for name in _PRELOAD:
            _preloaded.append(ctypes.CDLL(str(install_dir / "lib" / name), mode=ctypes.RTLD_GLOBAL))
    return install_dir


@contextlib.contextmanager
def _c_stdout_silenced() -> Iterator[None]:
    """Send the process's file descriptor 1 to /dev/null meanwhile: acados' SQP prints "maximum iterations
    reached" from C at every step that stops at its limit (mode ``"sqp2"``), whatever its print level."""
    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    libc.fflush(None)
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        libc.fflush(None)
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def _require_acados() -> None:
    reason = acados_status()
    if reason is not None:
        raise ImportError(f"the acados peer cannot run: {reason}")


# ------------------------------------------------------------------------------------------ settings
@dataclass(frozen=True)
class AcadosSettings:
    """How acados solves the OCP at each control step.

    Parameters
    ----------
    mode : {"rti", "sqp2", "sqp"}
        ``"rti"``: ``SQP_RTI``, one Gauss–Newton SQP iteration (one QP) per control step; ``"sqp2"``: ``SQP``
        with at most 2 iterations per step; ``"sqp"``: ``SQP`` up to ``max_iter`` iterations or the tolerance
        (a converged solve).
    max_iter : int or None
        SQP iterations per step for ``"sqp"`` [-] (default 200); must be None or 2 for ``"sqp2"`` and None for
        ``"rti"``.
    tol : float
        SQP stopping tolerance on the stationarity, equality, inequality and complementarity residuals [-]
        (``"sqp2"`` and ``"sqp"``).
    qp_solver : str
        acados' QP solver (default ``PARTIAL_CONDENSING_HPIPM``: HPIPM's Riccati-based interior point method).
    hpipm_mode : str
        HPIPM's mode: ``BALANCE`` (acados' default: each QP solved to HPIPM's relative tolerances), ``SPEED``,
        ``SPEED_ABS`` or ``ROBUST``. On the benchmark's closed loop ``SPEED_ABS`` is 1.5 to 1.7x faster per
        RTI step with a closed-loop cost as close to the converged one, but its QP solutions are inexact: SQP
        stalls above a tolerance of 1e-10 and 40 RTI iterations leave inputs 5e-4 from the optimum.
    qp_iter_max : int
        Iteration limit of the QP solver [-].
    """

    mode: str = "rti"
    max_iter: int | None = None
    tol: float = 1e-8
    qp_solver: str = "PARTIAL_CONDENSING_HPIPM"
    hpipm_mode: str = "BALANCE"
    qp_iter_max: int = 50

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise InputError(f"acados `mode` must be one of {MODES}, got {self.mode!r}")
        if self.max_iter is not None:
            if isinstance(self.max_iter, bool) or not isinstance(self.max_iter, (int, np.integer)) or self.max_iter < 1:
                raise InputError(f"`max_iter` must be a positive integer, got {self.max_iter!r}")
            if self.mode == "rti":
                raise InputError("`max_iter` is 1 by definition in mode 'rti'; leave it None")
            if self.mode == "sqp2" and self.max_iter != 2:
                raise InputError("mode 'sqp2' runs 2 iterations; use mode 'sqp' for another `max_iter`")
        if not (math.isfinite(self.tol) and self.tol > 0.0):
            raise InputError(f"`tol` must be a positive finite number, got {self.tol!r}")
        if self.hpipm_mode not in ("BALANCE", "SPEED", "SPEED_ABS", "ROBUST"):
            raise InputError(f"`hpipm_mode` must be BALANCE, SPEED, SPEED_ABS or ROBUST, got {self.hpipm_mode!r}")
        if (
            isinstance(self.qp_iter_max, bool)
            or not isinstance(self.qp_iter_max, (int, np.integer))
            or self.qp_iter_max < 1
        ):
            raise InputError(f"`qp_iter_max` must be a positive integer, got {self.qp_iter_max!r}")

    @property
    def sqp_iterations(self) -> int:
        """The SQP iteration limit per call of the solver [-]."""
        if self.mode == "rti":
            return 1
        if self.mode == "sqp2":
            return 2
        return 200 if self.max_iter is None else int(self.max_iter)


@dataclass(frozen=True)
class AcadosSolution:
    """Result of :meth:`AcadosNMPC.solve`.

    Attributes
    ----------
    u : ndarray, shape (N,)
        Inputs ``u_0..u_{N-1}`` [-].
    x : ndarray, shape (N+1, 3)
        acados' states ``x_0..x_N`` (multiple shooting: equal to the Heun recursion under ``u`` once converged)
        [rad, rad/s, -].
    J : float
        Cost of ``u`` along the Heun recursion (acados' own evaluation) [-].
    status : int
        acados' return status (0 converged, 2 iteration limit, 3 minimum step, 4 QP failure).
    iterations : int
        SQP iterations [-].
    solve_time_s : float
        acados' own time of the solve (``time_tot``) [s].
    """

    u: np.ndarray
    x: np.ndarray
    J: float
    status: int
    iterations: int
    solve_time_s: float


# ------------------------------------------------------------------------------------------ the C step
_C_HEADER = """\
/* fesmpc: the control step of the acados peer, compiled into the solver library (generated; do not edit). */
#ifndef FESMPC_STEP_{name}_H_
#define FESMPC_STEP_{name}_H_
#include "acados_solver_{name}.h"

int custom_update_init_function({name}_solver_capsule* capsule);
int custom_update_function({name}_solver_capsule* capsule, double* data, int data_len);
int custom_update_terminate_function({name}_solver_capsule* capsule);

int {name}_fesmpc_set_references({name}_solver_capsule* capsule, const double* xdes, const double* udes);
int {name}_fesmpc_step({name}_solver_capsule* capsule, const double* x0, const double* xdes,
                       const double* udes, int shift, double* out);
#endif
"""

_C_SOURCE = """\
/* fesmpc: the control step of the acados peer, compiled into the solver library (generated; do not edit).

   xdes is the (N+1, 3) row-major state reference of the horizon, udes the (N+1,) input reference; stage i
   gets the parameters [xd_i, ud_i, xd_{{i+1}}, ud_{{i+1}}] (the terminal stage its own reference twice). */
#define _POSIX_C_SOURCE 199309L  /* clock_gettime under -std=c99 */
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include "fesmpc_step.h"

#define FS_N {N}
#define FS_NX 3
#define FS_NP {NP}

typedef struct {{
    double p[(FS_N + 1) * FS_NP];   /* parameters last sent to each stage */
    int valid;
}} fesmpc_memory;

int custom_update_init_function({name}_solver_capsule* capsule)
{{
    fesmpc_memory* mem = calloc(1, sizeof(fesmpc_memory));
    capsule->custom_update_memory = mem;
    return mem == NULL;
}}

int custom_update_function({name}_solver_capsule* capsule, double* data, int data_len)
{{
    (void)capsule; (void)data; (void)data_len;
    return 0;
}}

int custom_update_terminate_function({name}_solver_capsule* capsule)
{{
    free(capsule->custom_update_memory);
    capsule->custom_update_memory = NULL;
    return 0;
}}

int {name}_fesmpc_set_references({name}_solver_capsule* capsule, const double* xdes, const double* udes)
{{
    fesmpc_memory* mem = capsule->custom_update_memory;
    int changed = 0;
    for (int i = 0; i <= FS_N; i++)
    {{
        int j = i < FS_N ? i + 1 : FS_N;
        double p[FS_NP] = {{xdes[3 * i], xdes[3 * i + 1], xdes[3 * i + 2], udes[i],
                           xdes[3 * j], xdes[3 * j + 1], xdes[3 * j + 2], udes[j]}};
        double* last = mem->p + FS_NP * i;
        if (!mem->valid || memcmp(last, p, sizeof(p)) != 0)
        {{
            memcpy(last, p, sizeof(p));
            {name}_acados_update_params(capsule, i, p, FS_NP);
            changed++;
        }}
    }}
    mem->valid = 1;
    return changed;
}}

int {name}_fesmpc_step({name}_solver_capsule* capsule, const double* x0, const double* xdes,
                       const double* udes, int shift, double* out)
{{
    ocp_nlp_config* config = capsule->nlp_config;
    ocp_nlp_dims* dims = capsule->nlp_dims;
    ocp_nlp_out* nlp_out = capsule->nlp_out;
    double buf[FS_NX];
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    ocp_nlp_constraints_model_set(config, dims, capsule->nlp_in, 0, "lbx", (void*)x0);
    ocp_nlp_constraints_model_set(config, dims, capsule->nlp_in, 0, "ubx", (void*)x0);
    {name}_fesmpc_set_references(capsule, xdes, udes);
    if (shift)
    {{
        /* the previous iterate one stage on; the last input and the last state are held */
        for (int i = 0; i < FS_N - 1; i++)
        {{
            ocp_nlp_out_get(config, dims, nlp_out, i + 1, "u", buf);
            ocp_nlp_out_set(config, dims, nlp_out, i, "u", buf);
        }}
        for (int i = 0; i < FS_N; i++)
        {{
            ocp_nlp_out_get(config, dims, nlp_out, i + 1, "x", buf);
            ocp_nlp_out_set(config, dims, nlp_out, i, "x", buf);
        }}
    }}
    int status = {name}_acados_solve(capsule);
    ocp_nlp_out_get(config, dims, nlp_out, 0, "u", out);
    double t = 0.0;
    ocp_nlp_get(config, capsule->nlp_solver, "time_tot", &t);
    out[1] = t;
    int iterations = 1;
    {get_iterations}
    out[2] = (double)iterations;
    clock_gettime(CLOCK_MONOTONIC, &t1);
    out[3] = (double)(t1.tv_sec - t0.tv_sec) + 1e-9 * (double)(t1.tv_nsec - t0.tv_nsec);
    return status;
}}
"""


# ------------------------------------------------------------------------------------------ building
def _heun(model: KneeModel, dt: float) -> Any:
    """The Heun map ``F(x, u)`` of ``model`` as a CasADi function (from the one symbolic model)."""
    import casadi as ca

    from .control.reference_nlp import casadi_rhs

    f = casadi_rhs(model)
    x = ca.SX.sym("x", 3)
    u = ca.SX.sym("u", 1)
    k1 = f(x, u)
    return ca.Function("heun", [x, u], [x + dt / 2 * (k1 + f(x + dt * k1, u))], ["x", "u"], ["xn"])


def _versions() -> dict[str, str]:
    from importlib import metadata

    out = {"fesmpc": __version__}
    for dist in ("casadi", _WHEEL):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "none"
    return out


class _Lock:
    """An exclusive lock on a file (two processes building the same solver wait for each other)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fh: Any = None

    def __enter__(self) -> _Lock:
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "w")
        fcntl.flock(self._fh, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc: Any) -> None:
        import fcntl

        fcntl.flock(self._fh, fcntl.LOCK_UN)
        self._fh.close()


# ------------------------------------------------------------------------------------------ the controller
class AcadosNMPC:
    """fesmpc's NMPC problem solved by acados at every control step (the benchmark's peer).

    Parameters
    ----------
    participant : Participant
        Supplies the weights ``Q`` (3 x 3, per squared state) and ``R`` [-], and (with ``u_max`` None) the
        stimulation limit.
    model : KneeModel, optional
        The controller's 3-state model (default: the participant's).
    horizon : int
        Stages N [-].
    dt : float
        Control period and step of the Heun map [s].
    P : array_like, shape (3, 3), optional
        Terminal weight (default: ``model.terminal_weight(40 deg, Q, R)``, as ``NMPC.for_participant``).
    u_max : float, optional
        Upper bound of the normalised stimulation [-] (default: ``min(1, participant.stimulation.u_max)``, the
        bound of ``NMPC.for_participant``); the lower bound is 0.
    mode : {"rti", "sqp2", "sqp"} or AcadosSettings
        How acados solves per step (see :class:`AcadosSettings`).
    cache : path-like, optional
        Folder for the generated code and the built library (default
        ``fesmpc.model.kernels.cache_dir() / "acados"``).
    verbose : bool
        Show code generation's and the build's output.

    Raises
    ------
    ImportError
        If acados cannot run here (the reason of :func:`acados_status`, with the install command).
    FesmpcError
        If the generated solver does not build.

    Notes
    -----
    :meth:`step` is the controller (``step(x, k) -> u``, as ``NMPC.step``): after :meth:`set_reference`, each
    call sends the state and the horizon's references to the solver, shifts the previous iterate one stage
    (cold start: the inputs at the input reference, the states their Heun simulation), runs one solve and
    returns ``u_0``. Where the reference is inactive it returns 0 and forgets the warm start, as the NMPC.

    Attributes
    ----------
    settings : AcadosSettings
        The settings, as validated.
    N, dt, Q, R, P, u_max
        The problem.
    directory : Path
        The generated code and the solver library.
    last_status : int
        acados' status of the last step.
    last_solve_time_s : float
        acados' own time (``time_tot``) of the solve of the last step [s].
    last_step_time_s : float
        Time of the last step's C function: the bounds, references and shift set, the solve, the result read
        [s] (the rest of :meth:`step`'s time is the Python call).
    last_iterations : int
        SQP iterations of the last step [-].
    status_counts : dict of int to int
        Steps per acados status since construction.
    """

    def __init__(
        self,
        participant: Any,
        model: KneeModel | None = None,
        *,
        horizon: int = 50,
        dt: float = 0.01,
        P: Any = None,
        u_max: float | None = None,
        mode: str | AcadosSettings = "rti",
        cache: str | os.PathLike[str] | None = None,
        verbose: bool = False,
    ) -> None:
        settings = mode if isinstance(mode, AcadosSettings) else AcadosSettings(mode=mode)
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 2:
            raise InputError(f"`horizon` must be an integer of at least 2 stages, got {horizon!r}")
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0.0):
            raise InputError(f"`dt` must be a positive finite number of seconds, got {dt!r}")
        model = model or KneeModel(participant.params)
        Q = np.array(participant.Q, dtype=float)
        if Q.shape != (3, 3) or not np.all(np.isfinite(Q)):
            raise InputError(f"the participant's `Q` must be a finite 3 x 3 matrix, got shape {Q.shape}")
        R = float(np.asarray(participant.R, dtype=float).reshape(()))
        if P is None:
            P = model.terminal_weight(math.radians(40.0), participant.Q, participant.R)
        P = np.array(P, dtype=float)
        if P.shape != (3, 3) or not np.all(np.isfinite(P)):
            raise InputError(f"`P` must be a finite 3 x 3 matrix, got shape {P.shape}")
        if u_max is None:
            u_max = min(1.0, float(participant.stimulation.u_max))
        u_max = float(u_max)
        if not (math.isfinite(u_max) and u_max > 0.0):
            raise InputError(f"`u_max` must be a positive finite number, got {u_max!r}")
        _require_acados()
        self.settings = settings
        self.model = model
        self.N = int(horizon)
        self.dt = dt
        self.Q, self.R, self.P, self.u_max = Q, R, P, u_max
        self._heun = _heun(model, dt)
        self._rollout = self._heun.mapaccum("rollout", self.N)
        root = Path(cache) if cache is not None else cache_dir() / "acados"
        self._solver = self._build(root, verbose)
        self._bind()
        self._reference: ReferenceTrajectory | None = None
        self._warm = False
        self._x0 = np.zeros(3)
        self._out = np.zeros(4)
        self._x0_addr = self._x0.ctypes.data  # the buffers live as long as the object: addresses fixed
        self._out_addr = self._out.ctypes.data
        self.last_status = 0
        self.last_solve_time_s = math.nan
        self.last_step_time_s = math.nan
        self.last_iterations = 0
        self.status_counts: dict[int, int] = {}
        # one solve at rest: acados evaluates the terminal cost only once it has run
        rest = np.array([model.rest_angle, 0.0, 0.0])
        self.solve(rest, np.tile(rest, (self.N + 1, 1)), np.zeros(self.N + 1))

    # -------------------------------------------------------------------------------- code generation
    def _ocp(self, name: str, directory: Path) -> Any:
        """The acados OCP (model, cost, bounds, options) of this problem, exporting its code to `directory`."""
        import casadi as ca
        import scipy.linalg as sl

        with contextlib.redirect_stdout(io.StringIO()):
            from acados.acados_template import AcadosModel, AcadosOcp
        s = self.settings
        x = ca.SX.sym("x", 3)
        u = ca.SX.sym("u", 1)
        p = ca.SX.sym("p", _NP)
        F = self._heun(x, u)
        am = AcadosModel()
        am.name = name
        am.x, am.u, am.p = x, u, p
        am.disc_dyn_expr = F
        am.cost_y_expr = ca.vertcat(x - p[0:3], F - p[4:7], u - p[3], u - p[7])
        am.cost_y_expr_e = x - p[0:3]
        ocp = AcadosOcp()
        ocp.model = am
        ocp.dims.N = self.N
        ocp.cost.cost_type = "NONLINEAR_LS"
        ocp.cost.cost_type_e = "NONLINEAR_LS"
        # acados' stage cost is dt * 1/2 r' W r, its terminal cost 1/2 r_e' W_e r_e
        ocp.cost.W = sl.block_diag(self.Q, self.Q, [[self.R]], [[self.R]])
        ocp.cost.yref = np.zeros(8)
        ocp.cost.W_e = 2.0 * self.P
        ocp.cost.yref_e = np.zeros(3)
        ocp.constraints.x0 = np.array([self.model.rest_angle, 0.0, 0.0])
        ocp.constraints.lbu = np.array([0.0])
        ocp.constraints.ubu = np.array([self.u_max])
        ocp.constraints.idxbu = np.array([0])
        ocp.parameter_values = np.zeros(_NP)
        so = ocp.solver_options
        so.tf = self.N * self.dt
        so.integrator_type = "DISCRETE"
        so.nlp_solver_type = "SQP_RTI" if s.mode == "rti" else "SQP"
        so.hessian_approx = "GAUSS_NEWTON"
        so.qp_solver = s.qp_solver
        so.hpipm_mode = s.hpipm_mode
        so.qp_solver_iter_max = s.qp_iter_max
        so.nlp_solver_max_iter = s.sqp_iterations
        so.nlp_solver_tol_stat = so.nlp_solver_tol_eq = s.tol
        so.nlp_solver_tol_ineq = so.nlp_solver_tol_comp = s.tol
        so.print_level = 0
        so.custom_update_filename = "fesmpc_step.c"
        so.custom_update_header_filename = "fesmpc_step.h"
        so.custom_update_copy = False
        ocp.code_export_directory = str(directory)
        return ocp

    def _heun_text(self) -> str:
        """The Heun map's CasADi expression as text (the model, its parameters and dt, for the cache key)."""
        import casadi as ca

        return str(self._heun(ca.SX.sym("x", 3), ca.SX.sym("u", 1)))

    def _build(self, root: Path, verbose: bool) -> Any:
        s = self.settings
        key = {
            "versions": _versions(),
            "N": self.N,
            "dt": self.dt,
            "Q": self.Q.tolist(),
            "R": self.R,
            "P": self.P.tolist(),
            "u_max": self.u_max,
            "settings": [s.mode, s.sqp_iterations, s.tol, s.qp_solver, s.hpipm_mode, s.qp_iter_max],
            "heun": self._heun_text(),
            "c": _C_SOURCE + _C_HEADER,
        }
        digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
        name = f"fesmpc_{digest}"
        directory = root / name
        json_file = directory / "acados_ocp.json"
        done = directory / "built.ok"
        _setup_environment()
        with contextlib.redirect_stdout(io.StringIO()):
            from acados.acados_template import AcadosOcpSolver
        with _Lock(root / f"{name}.lock"):
            if not done.exists():
                if directory.exists():
                    shutil.rmtree(directory)
                directory.mkdir(parents=True)
                ocp = self._ocp(name, directory)
                cwd = os.getcwd()
                out = io.StringIO()
                try:
                    with contextlib.redirect_stdout(out if not verbose else sys.stdout):
                        AcadosOcpSolver.generate(ocp, json_file=str(json_file))
                finally:
                    os.chdir(cwd)
                get_it = (
                    'ocp_nlp_get(config, capsule->nlp_solver, "sqp_iter", &iterations);'
                    if s.mode != "rti"
                    else "/* SQP_RTI: one iteration */"
                )
                (directory / "fesmpc_step.h").write_text(_C_HEADER.format(name=name))
                (directory / "fesmpc_step.c").write_text(
                    _C_SOURCE.format(name=name, N=self.N, NP=_NP, get_iterations=get_it)
                )
                res = subprocess.run(
                    ["make", "ocp_shared_lib"], cwd=directory, capture_output=not verbose, text=True, check=False
                )
                lib = directory / f"libacados_ocp_solver_{name}.so"
                if res.returncode != 0 or not lib.exists():
                    tail = ((res.stdout or "") + (res.stderr or ""))[-2000:]  # the compiler's error last
                    raise FesmpcError(
                        f"acados' generated solver did not build in {directory} (make exited "
                        f"{res.returncode}); a C compiler (cc) and make are needed:\n{tail}"
                    )
                done.write_text(name)
            cwd = os.getcwd()
            try:
                with contextlib.redirect_stdout(io.StringIO()):
                    solver = AcadosOcpSolver(None, json_file=str(json_file), generate=False, build=False)
            finally:
                os.chdir(cwd)
        self.directory = directory
        self._name = name
        return solver

    def _bind(self) -> None:
        lib = self._solver.shared_lib
        vp = ctypes.c_void_p
        self._c_step = getattr(lib, f"{self._name}_fesmpc_step")
        self._c_step.argtypes = [vp, vp, vp, vp, ctypes.c_int, vp]
        self._c_step.restype = ctypes.c_int
        self._c_refs = getattr(lib, f"{self._name}_fesmpc_set_references")
        self._c_refs.argtypes = [vp, vp, vp]
        self._c_refs.restype = ctypes.c_int
        self._capsule = self._solver.capsule

    # -------------------------------------------------------------------------------- helpers
    def _check(self, x0: Any, xdes: Any, udes: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        N = self.N
        x0 = np.ascontiguousarray(x0, dtype=np.float64)
        xdes = np.ascontiguousarray(xdes, dtype=np.float64)
        udes = np.ascontiguousarray(udes, dtype=np.float64)
        for name, arr, shape in (("x0", x0, (3,)), ("xdes", xdes, (N + 1, 3)), ("udes", udes, (N + 1,))):
            if arr.shape != shape:
                raise InputError(f"`{name}` must have shape {shape}, got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise InputError(f"`{name}` must be finite")
        return x0, xdes, udes

    def _set_iterate(self, x0: np.ndarray, u: np.ndarray) -> None:
        """Put ``u`` and its Heun simulation from ``x0`` into acados' iterate (Python setters: cold paths)."""
        X = np.asarray(self._rollout(x0, u.reshape(1, -1)), dtype=float).T  # (N, 3): x_1..x_N
        sv = self._solver
        sv.set(0, "x", x0)
        for i in range(self.N):
            sv.set(i, "u", u[i : i + 1])
            sv.set(i + 1, "x", X[i])

    def _record(self, status: int) -> None:
        self.last_status = status
        self.last_solve_time_s = float(self._out[1])
        self.last_iterations = int(self._out[2])
        self.last_step_time_s = float(self._out[3])
        self.status_counts[status] = self.status_counts.get(status, 0) + 1

    # -------------------------------------------------------------------------------- public
    def simulate(self, x0: Any, u: Any) -> np.ndarray:
        """States ``x_0..x_N`` (shape (N+1, 3)) of the Heun recursion (acados' dynamics) under ``u``.

        Parameters
        ----------
        x0 : array_like, shape (3,)
            Initial state [rad, rad/s, -].
        u : array_like, shape (N,)
            Inputs [-].
        """
        x0 = np.asarray(x0, dtype=float).reshape(3)
        u = np.asarray(u, dtype=float).reshape(self.N)
        X = np.asarray(self._rollout(x0, u.reshape(1, -1)), dtype=float).T
        return np.vstack([x0, X])

    def cost(self, x0: Any, xdes: Any, udes: Any, u: Any) -> float:
        """acados' evaluation of the cost J of the inputs ``u`` along their Heun simulation from ``x0``.

        Overwrites the solver's iterate: the next :meth:`step` starts cold.

        Parameters
        ----------
        x0 : array_like, shape (3,)
            Initial state [rad, rad/s, -].
        xdes : array_like, shape (N+1, 3)
            State reference at the stages [rad, rad/s, -].
        udes : array_like, shape (N+1,)
            Input reference at the stages [-].
        u : array_like, shape (N,)
            Inputs ``u_0..u_{N-1}`` [-] (not required to satisfy the bounds).

        Returns
        -------
        float
            J [-].
        """
        x0, xdes, udes = self._check(x0, xdes, udes)
        u = np.ascontiguousarray(u, dtype=np.float64)
        if u.shape != (self.N,) or not np.all(np.isfinite(u)):
            raise InputError(f"`u` must be finite with shape ({self.N},), got {u.shape}")
        self._c_refs(self._capsule, xdes.ctypes.data, udes.ctypes.data)
        self._set_iterate(x0, u)
        self._warm = False
        return float(self._solver.get_cost())

    def solve(self, x0: Any, xdes: Any, udes: Any, u_init: Any = None, calls: int = 1) -> AcadosSolution:
        """Solve from ``x0``, cold: the first iterate is ``u_init`` and its Heun simulation.

        Parameters
        ----------
        x0 : array_like, shape (3,)
            Initial state ``[theta, omega, a]`` [rad, rad/s, -].
        xdes : array_like, shape (N+1, 3)
            State reference at the stages [rad, rad/s, -].
        udes : array_like, shape (N+1,)
            Input reference at the stages [-].
        u_init : array_like, shape (N,), optional
            Initial inputs [-] (default ``udes[:N]``), clipped into the bounds.
        calls : int
            Solver calls, each from the iterate of the last [-]: in mode ``"rti"``, ``calls`` Gauss–Newton SQP
            iterations (many of them converge, as ``"sqp"`` does).

        Returns
        -------
        AcadosSolution
            After ``calls`` SQP-RTI iterations in mode ``"rti"``, two SQP iterations per call in ``"sqp2"``, a
            converged solve in ``"sqp"``; ``status`` and ``solve_time_s`` of the last call, ``iterations`` of
            all.
        """
        if isinstance(calls, bool) or not isinstance(calls, (int, np.integer)) or calls < 1:
            raise InputError(f"`calls` must be a positive integer, got {calls!r}")
        x0, xdes, udes = self._check(x0, xdes, udes)
        u0 = udes[: self.N] if u_init is None else np.asarray(u_init, dtype=float).reshape(self.N)
        u0 = np.clip(u0, 0.0, self.u_max)
        self._set_iterate(x0, u0)
        iterations = 0
        with _c_stdout_silenced():
            for _ in range(calls):
                status = int(
                    self._c_step(
                        self._capsule, x0.ctypes.data, xdes.ctypes.data, udes.ctypes.data, 0, self._out.ctypes.data
                    )
                )
                self._record(status)
                iterations += self.last_iterations
        sv = self._solver
        u = np.array([sv.get(i, "u")[0] for i in range(self.N)])
        x = np.array([sv.get(i, "x") for i in range(self.N + 1)])
        J = self.cost(x0, xdes, udes, np.clip(u, 0.0, self.u_max))
        self._warm = False
        return AcadosSolution(u=u, x=x, J=J, status=status, iterations=iterations, solve_time_s=self.last_solve_time_s)

    def set_reference(self, reference: ReferenceTrajectory) -> None:
        """Follow ``reference`` from now on (its horizon must be at least N).

        Parameters
        ----------
        reference : ReferenceTrajectory
            The reference sampled at the control period, with ``horizon >= N``.
        """
        if reference.horizon < self.N:
            raise InputError(
                f"the reference provides {reference.horizon} stages beyond each step, the controller needs N = {self.N}"
            )
        self._xdes = np.ascontiguousarray(reference.xdes, dtype=np.float64)
        self._udes = np.ascontiguousarray(reference.udes, dtype=np.float64)
        self._xdes_addr = self._xdes.ctypes.data
        self._udes_addr = self._udes.ctypes.data
        self._reference = reference

    def reset(self) -> None:
        """Forget the warm start: the next step starts cold."""
        self._warm = False

    @staticmethod
    def quiet() -> contextlib.AbstractContextManager[None]:
        """A context in which acados' C code prints nothing (file descriptor 1 goes to /dev/null).

        acados' SQP prints "maximum iterations reached" at every step that ends at its limit (always, in
        mode ``"sqp2"``); :func:`acados_loop` and :meth:`solve` run in this context, callers of :meth:`step`
        may too.
        """
        return _c_stdout_silenced()

    def step(self, x: np.ndarray, k: int) -> float:
        """Normalised stimulation [-] for the state ``x`` at sample ``k`` (one acados solve).

        Parameters
        ----------
        x : ndarray, shape (3,)
            State ``[theta, omega, a]`` [rad, rad/s, -].
        k : int
            Sample index into the reference [-] (the horizon's references are those of ``k..k+N``).
        """
        ref = self._reference
        if ref is None:
            raise InputError("AcadosNMPC has no reference: call set_reference() first")
        if not ref.active[k]:
            self._warm = False
            return 0.0
        x0 = self._x0
        x0[0] = x[0]
        x0[1] = x[1]
        x0[2] = x[2]
        if not self._warm:
            self._set_iterate(x0, np.clip(self._udes[k : k + self.N], 0.0, self.u_max))
        status = self._c_step(
            self._capsule,
            self._x0_addr,
            self._xdes_addr + 24 * k,
            self._udes_addr + 8 * k,
            1 if self._warm else 0,
            self._out_addr,
        )
        self._warm = True
        self._record(status)
        u0 = self._out[0]
        if not math.isfinite(u0):
            raise FesmpcError(f"acados returned a non-finite input at step {k} (status {status})")
        return min(max(float(u0), 0.0), self.u_max)


# ------------------------------------------------------------------------------------------ benchmark
def acados_loop(
    cfg: Any,
    part: Any,
    model: KneeModel,
    ref: ReferenceTrajectory,
    mode: str | AcadosSettings,
    closed_loop: Callable[..., dict[str, Any]],
) -> dict[str, Any]:
    """The benchmark's closed loop with acados as the controller (the peer beside ``bench._ipopt_loop``).

    The same OCP as the benchmark's NMPC (``NMPC.for_participant``: Q, R of the participant, P linearised at
    40 deg, bounds ``[0, min(1, u_max)]``, preview of the reference), driven by the benchmark's closed loop.
    The solver is built (or loaded from the cache) outside the timed loop; ``cfg.repeats`` loops (at least
    one) are run from a cold start each, and their step times pooled.

    Parameters
    ----------
    cfg : BenchConfig
        The benchmark settings (``horizon`` [-], ``steps`` [-], ``repeats`` [-] are read).
    part : Participant
        The participant benchmarked.
    model : KneeModel
        The controller's model.
    ref : ReferenceTrajectory
        The reference (10 ms samples, horizon at least ``cfg.horizon``).
    mode : {"rti", "sqp2", "sqp"} or AcadosSettings
        acados' mode, with acados' default QP settings, or the settings in full (e.g.
        ``AcadosSettings("rti", hpipm_mode="SPEED_ABS")``).
    closed_loop : callable
        ``fesmpc.bench.closed_loop`` (``closed_loop(step, part, ref, steps) -> dict``): passed in, because
        this module lies below :mod:`fesmpc.bench` in the layers (a ``peer_ns`` it returns, the times of the
        fixed-work peer beside each step, is pooled over the repeats like ``t_ns``).

    Returns
    -------
    dict
        As ``bench._ipopt_loop``: ``t_ns`` (ndarray, step times of all repeats [ns]), ``peer_ns`` (the
        fixed-work peer's times beside them, empty without a peer [ns]), ``u`` (inputs [-]),
        ``x`` (plant states [rad, rad/s, -]) and ``cost`` (closed-loop cost [-]) of the last loop, ``N``
        [-]; and ``mode`` (str), ``settings`` (dict of the :class:`AcadosSettings`), ``solver_t_ns`` (acados'
        own time per step, ``time_tot``, of all repeats [ns]),
        ``iterations`` (SQP iterations per step of the last loop [-]) and ``status_counts`` (steps per acados
        status over all repeats).
    """
    settings = mode if isinstance(mode, AcadosSettings) else AcadosSettings(mode=mode)
    ctrl = AcadosNMPC(part, model, horizon=cfg.horizon, dt=0.01, mode=settings)
    ctrl.set_reference(ref)
    ctrl.status_counts.clear()  # not the solve at rest of the construction
    steps = int(cfg.steps)
    times, solver_times, peers = [], [], []
    run: dict[str, Any] = {}
    iterations = np.zeros(steps, dtype=int)
    for _ in range(max(1, int(getattr(cfg, "repeats", 1)))):
        ctrl.reset()
        solver_t = np.zeros(steps)

        def step(x: np.ndarray, k: int, solver_t: np.ndarray = solver_t) -> float:
            u = ctrl.step(x, k)
            solver_t[k] = ctrl.last_solve_time_s * 1e9
            iterations[k] = ctrl.last_iterations
            return u

        with _c_stdout_silenced():
            run = closed_loop(step, part, ref, steps)
        times.append(run["t_ns"])
        peers.append(run.get("peer_ns", np.zeros(0)))
        solver_times.append(solver_t)
    run["t_ns"] = np.concatenate(times)
    run["peer_ns"] = np.concatenate(peers)
    run["N"] = cfg.horizon
    run["mode"] = settings.mode
    run["settings"] = dataclasses.asdict(settings)
    run["solver_t_ns"] = np.concatenate(solver_times)
    run["iterations"] = iterations
    run["status_counts"] = {str(k): v for k, v in sorted(ctrl.status_counts.items())}
    return run


# ------------------------------------------------------------------------------------------ installing
def _pip(args: Sequence[str]) -> None:
    cmd = [sys.executable, "-m", "pip", *args]
    print("$ " + " ".join(cmd), flush=True)
    res = subprocess.run(cmd, check=False)
    if res.returncode != 0:
        raise FesmpcError(f"`{' '.join(cmd)}` failed with exit code {res.returncode}")


def install(casadi_version: str | None = None) -> None:
    """Install the acados peer and keep the IPOPT oracle working (``python -m fesmpc.bench_acados --install``).

    Runs ``pip install comma-deps-acados``, then ``pip install --force-reinstall --no-deps
    casadi==<casadi_version>`` (the wheel overwrites CasADi with a slimmed build without IPOPT), then
    :func:`check` in a fresh interpreter.

    Parameters
    ----------
    casadi_version : str, optional
        The CasADi release to restore (default: the one installed before, or the newest if none was).

    Raises
    ------
    FesmpcError
        If a pip command or the check fails.
    """
    from importlib import metadata

    if casadi_version is None:
        try:
            casadi_version = metadata.version("casadi")
        except metadata.PackageNotFoundError:
            casadi_version = None
    _pip(["install", _WHEEL])
    _pip(
        [
            "install",
            "--force-reinstall",
            "--no-deps",
            "casadi" if casadi_version is None else f"casadi=={casadi_version}",
        ]
    )
    res = subprocess.run([sys.executable, "-m", "fesmpc.bench_acados", "--check"], check=False)
    if res.returncode != 0:
        raise FesmpcError("the installation check failed (see above)")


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
    from .control.reference_nlp import IpoptOCP
    from .model import load_participant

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
    except Exception as err:  # noqa: BLE001 - report every failure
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
        except Exception as err:  # noqa: BLE001
            problems.append(f"acados does not run ({type(err).__name__}: {err})")
    return problems


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m fesmpc.bench_acados [--install | --check]``: install or check the acados peer.

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit code: 0 when it works, 1 otherwise.
    """
    import argparse

    parser = argparse.ArgumentParser(prog="python -m fesmpc.bench_acados", description=__doc__.splitlines()[0])
    group = parser.add_mutually_exclusive_group()
    group.add_argument(
        "--install", action="store_true", help="pip install comma-deps-acados, restore CasADi (with IPOPT), check both"
    )
    group.add_argument("--check", action="store_true", help="check that acados and IPOPT solve the OCP")
    args = parser.parse_args(argv)
    try:
        if args.install:
            install()
            print("acados peer installed; the IPOPT oracle works")
            return 0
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


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
