"""The acados peer's controller: fesmpc's NMPC problem solved by acados at every control step.

Each control step is one call into C (the control step of :mod:`.codegen`, compiled into the solver library):
the initial-state bound, the stage parameters whose reference changed, the shift of the previous iterate and
the solve. The solver is built, or loaded from the cache, on construction (:mod:`.build`).
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..control.reference import ReferenceTrajectory
from ..defaults import DT_S, HORIZON
from ..errors import FesmpcError, InputError
from ..model import KneeModel
from ..model.kernels import cache_dir
from .build import build_solver
from .environment import require_acados
from .ocp import OcpProblem, heun
from .quiet import c_stdout_silenced
from .settings import AcadosSettings, AcadosSolution

__all__ = ["AcadosNMPC"]


def _matrix3(value: Any, what: str) -> np.ndarray:
    """``value`` as a finite 3 x 3 float matrix.

    Parameters
    ----------
    value : array_like
        The matrix.
    what : str
        Its name in the error message.

    Returns
    -------
    ndarray, shape (3, 3)
        A float copy.

    Raises
    ------
    InputError
        If it is not finite or not 3 x 3.
    """
    M = np.array(value, dtype=float)
    if M.shape != (3, 3) or not np.all(np.isfinite(M)):
        raise InputError(f"{what} must be a finite 3 x 3 matrix, got shape {M.shape}")
    return M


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
        horizon: int = HORIZON,
        dt: float = DT_S,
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
        Q = _matrix3(participant.Q, "the participant's `Q`")
        R = float(np.asarray(participant.R, dtype=float).reshape(()))
        if P is None:
            P = model.terminal_weight(math.radians(40.0), participant.Q, participant.R)
        P = _matrix3(P, "`P`")
        if u_max is None:
            u_max = min(1.0, float(participant.stimulation.u_max))
        u_max = float(u_max)
        if not (math.isfinite(u_max) and u_max > 0.0):
            raise InputError(f"`u_max` must be a positive finite number, got {u_max!r}")
        require_acados()
        self.settings = settings
        self.model = model
        self.N = int(horizon)
        self.dt = dt
        self.Q, self.R, self.P, self.u_max = Q, R, P, u_max
        self._heun = heun(model, dt)
        self._rollout = self._heun.mapaccum("rollout", self.N)
        problem = OcpProblem(
            N=self.N,
            dt=dt,
            Q=Q,
            R=R,
            P=P,
            u_max=u_max,
            x_rest=np.array([model.rest_angle, 0.0, 0.0]),
            settings=settings,
            heun=self._heun,
        )
        root = Path(cache) if cache is not None else cache_dir() / "acados"
        built = build_solver(problem, root, verbose)
        self._solver = built.solver
        self.directory = built.directory
        self._name = built.name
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

    def _bind(self) -> None:
        """Bind the C control step and the reference setter of the solver library (ctypes signatures)."""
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
        """Initial state and references as contiguous float arrays of the horizon's shapes.

        Parameters
        ----------
        x0 : array_like, shape (3,)
            Initial state [rad, rad/s, -].
        xdes : array_like, shape (N+1, 3)
            State reference at the stages [rad, rad/s, -].
        udes : array_like, shape (N+1,)
            Input reference at the stages [-].

        Returns
        -------
        tuple of ndarray
            ``(x0, xdes, udes)``, C-contiguous float64.

        Raises
        ------
        InputError
            If a shape is wrong or a value is not finite.
        """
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
        """Put ``u`` and its Heun simulation from ``x0`` into acados' iterate (Python setters: cold paths).

        Parameters
        ----------
        x0 : ndarray, shape (3,)
            Initial state [rad, rad/s, -].
        u : ndarray, shape (N,)
            Inputs [-].
        """
        X = np.asarray(self._rollout(x0, u.reshape(1, -1)), dtype=float).T  # (N, 3): x_1..x_N
        sv = self._solver
        sv.set(0, "x", x0)
        for i in range(self.N):
            sv.set(i, "u", u[i : i + 1])
            sv.set(i + 1, "x", X[i])

    def _record(self, status: int) -> None:
        """Keep the last C step's status and figures (``out``: u_0, solve time [s], iterations, step time [s]).

        Parameters
        ----------
        status : int
            acados' return status of the step.
        """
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

        Returns
        -------
        ndarray, shape (N+1, 3)
            ``x_0..x_N`` [rad, rad/s, -].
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
        with c_stdout_silenced():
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

        Returns
        -------
        contextlib.AbstractContextManager
            The context (:func:`fesmpc.bench_acados.quiet.c_stdout_silenced`).
        """
        return c_stdout_silenced()

    def step(self, x: np.ndarray, k: int) -> float:
        """Normalised stimulation [-] for the state ``x`` at sample ``k`` (one acados solve).

        Parameters
        ----------
        x : ndarray, shape (3,)
            State ``[theta, omega, a]`` [rad, rad/s, -].
        k : int
            Sample index into the reference [-] (the horizon's references are those of ``k..k+N``).

        Returns
        -------
        float
            ``u_0`` of the solve, clipped into ``[0, u_max]`` [-]; 0 where the reference is inactive.

        Raises
        ------
        InputError
            If no reference was set.
        FesmpcError
            If acados returns a non-finite input.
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
