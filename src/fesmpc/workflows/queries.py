"""One-shot questions about a participant's model, answered as JSON-ready dicts (``fesmpc linearize``,
``fesmpc solve``): the equilibrium and linearisation at an angle, and one open-loop OCP from rest."""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np

from ..defaults import DT_S, HORIZON
from ..model import LB_TO_KG, KneeModel, load_participant

__all__ = ["linearization", "solve_from_rest"]


def _model(participant: str, load_lb: float) -> tuple[Any, KneeModel]:
    part = load_participant(participant)
    return part, KneeModel(part.params.with_load(load_lb * LB_TO_KG) if load_lb else part.params)


def linearization(participant: str, angle_deg: float, load_lb: float = 0.0) -> dict[str, Any]:
    """The equilibrium ``a_eq = u_eq``, the linearisation ``A``, ``B`` and the CARE weight ``P`` (the
    participant's Q and R) at an angle.

    Parameters
    ----------
    participant : str
        Built-in name or participant file.
    angle_deg : float
        Knee flexion angle [deg].
    load_lb : float
        Weight added to the machine arm [lb].
    """
    part, model = _model(participant, load_lb)
    theta = math.radians(angle_deg)
    lin = model.linearize(theta)
    P = model.terminal_weight(theta, part.Q, part.R)
    return {
        "participant": part.name,
        "angle_deg": angle_deg,
        "a_eq": lin.a_eq,
        "u_eq": lin.u_eq,
        "A": lin.A.tolist(),
        "B": lin.B.tolist(),
        "P": P.tolist(),
    }


def solve_from_rest(
    participant: str,
    theta0_deg: float,
    ref_deg: float,
    *,
    iterations: int | None = None,
    tol: float | None = None,
    step: Literal["adaptive", "bb", "newton"] = "adaptive",
    horizon: int = HORIZON,
    dt: float = DT_S,
    terminal_angle_deg: float | None = None,
    load_lb: float = 0.0,
) -> dict[str, Any]:
    """One open-loop OCP from rest (``omega = a = 0``) to a reference held over the horizon.

    Parameters
    ----------
    participant : str
        Built-in name or participant file.
    theta0_deg : float
        Initial angle [deg].
    ref_deg : float
        Reference angle [deg].
    iterations : int, optional
        Gradient iterations (default 10; with ``tol``: the cap, default 100000).
    tol : float, optional
        Iterate until the projected gradient norm is at most this.
    step : {"adaptive", "bb", "newton"}
        Step rule.
    horizon : int
        Stages N.
    dt : float
        Stage length [s].
    terminal_angle_deg : float, optional
        Angle of the CARE terminal weight [deg] (default: the reference).
    load_lb : float
        Weight added to the machine arm [lb].

    Returns
    -------
    dict
        ``J``, ``J_initial``, ``iterations``, ``grad_norm``, ``status``, ``solve_time_us``, ``u``,
        ``theta_deg`` and the problem's settings.
    """
    from ..control.gpm import GPMSolver, GradientProjection
    from ..control.ocp import OCP, InputBox, QuadraticCost

    part, model = _model(participant, load_lb)
    theta_ref = math.radians(ref_deg)
    a_eq, u_eq = model.equilibrium(theta_ref)
    terminal = theta_ref if terminal_angle_deg is None else math.radians(terminal_angle_deg)
    P = model.terminal_weight(terminal, part.Q, part.R)
    bounds = InputBox(0.0, min(1.0, part.stimulation.u_max))
    ocp = OCP(model, QuadraticCost(part.Q, part.R, P), bounds, horizon, dt)
    if tol is not None:
        method = GradientProjection(max_iter=iterations or 100_000, tol=tol, step=step)
    else:
        method = GradientProjection(max_iter=iterations or 10, step=step)
    N = ocp.N
    xdes = np.tile([theta_ref, 0.0, a_eq], (N + 1, 1))
    udes = np.full(N + 1, u_eq)
    x0 = np.array([math.radians(theta0_deg), 0.0, 0.0])
    sol = GPMSolver(ocp, method).solve(x0, xdes, udes)
    return {
        "participant": part.name,
        "theta0_deg": theta0_deg,
        "ref_deg": ref_deg,
        "N": N,
        "dt_s": dt,
        "step": step,
        "J": sol.J,
        "J_initial": sol.J_initial,
        "iterations": sol.iterations,
        "grad_norm": sol.grad_norm,
        "status": sol.status.name.lower(),
        "status_text": sol.status.value,
        "solve_time_us": sol.solve_time_s * 1e6,
        "u": sol.u.tolist(),
        "theta_deg": np.rad2deg(sol.x[:, 0]).tolist(),
    }
