"""The benchmark's closed loop with acados as the controller (the peer beside ``bench._ipopt_loop``)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from ..control.reference import ReferenceTrajectory
from ..model import KneeModel
from .quiet import c_stdout_silenced
from .settings import AcadosSettings
from .solver import AcadosNMPC

__all__ = ["acados_loop"]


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
            """The controller's step, recording acados' own time [ns] and iterations [-] of step ``k``."""
            u = ctrl.step(x, k)
            solver_t[k] = ctrl.last_solve_time_s * 1e9
            iterations[k] = ctrl.last_iterations
            return u

        with c_stdout_silenced():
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
