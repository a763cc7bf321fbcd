"""fesmpc's OCP as an acados OCP: the Heun map as discrete dynamics, the cost as nonlinear least squares.

It is exactly the discrete problem of fesmpc's NMPC (:mod:`fesmpc.control.reference_nlp`, ``docs/nmpc.md``)::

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

CasADi, SciPy's linear algebra and acados are imported when a function here needs them.
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..model import KneeModel
from .codegen import HEADER, SOURCE
from .settings import AcadosSettings

__all__ = ["NP", "OcpProblem", "heun", "heun_text", "acados_ocp"]

#: Stage parameters [-]: ``[xd_k (3), ud_k, xd_{k+1} (3), ud_{k+1}]``.
NP = 8


def heun(model: KneeModel, dt: float) -> Any:
    """The Heun map ``F(x, u)`` of ``model`` as a CasADi function (from the one symbolic model).

    Parameters
    ----------
    model : KneeModel
        The controller's 3-state model.
    dt : float
        Step of the map (the control period) [s].

    Returns
    -------
    casadi.Function
        ``heun(x, u) -> xn``: ``x`` (3,) [rad, rad/s, -], ``u`` (1,) [-], ``xn`` the state ``dt`` later.
    """
    import casadi as ca

    from ..control.reference_nlp import casadi_rhs

    f = casadi_rhs(model)
    x = ca.SX.sym("x", 3)
    u = ca.SX.sym("u", 1)
    k1 = f(x, u)
    return ca.Function("heun", [x, u], [x + dt / 2 * (k1 + f(x + dt * k1, u))], ["x", "u"], ["xn"])


def heun_text(heun_map: Any) -> str:
    """The Heun map's CasADi expression as text (the model, its parameters and dt, for the cache key).

    Parameters
    ----------
    heun_map : casadi.Function
        The map of :func:`heun`.

    Returns
    -------
    str
        The printed symbolic expression of ``heun_map(x, u)``.
    """
    import casadi as ca

    return str(heun_map(ca.SX.sym("x", 3), ca.SX.sym("u", 1)))


@dataclass(frozen=True, eq=False)
class OcpProblem:
    """The numbers of one OCP instance, as validated by :class:`~fesmpc.bench_acados.AcadosNMPC`.

    Attributes
    ----------
    N : int
        Stages [-].
    dt : float
        Control period and step of the Heun map [s].
    Q : ndarray, shape (3, 3)
        Stage weight of the state error [per squared state unit].
    R : float
        Stage weight of the input error [-].
    P : ndarray, shape (3, 3)
        Terminal weight [per squared state unit].
    u_max : float
        Upper bound of the input (the lower is 0) [-].
    x_rest : ndarray, shape (3,)
        State at rest, the initial-state bound until the first solve [rad, rad/s, -].
    settings : AcadosSettings
        How acados solves.
    heun : casadi.Function
        The Heun map of :func:`heun`.
    """

    N: int
    dt: float
    Q: np.ndarray
    R: float
    P: np.ndarray
    u_max: float
    x_rest: np.ndarray
    settings: AcadosSettings
    heun: Any


def acados_ocp(problem: OcpProblem, name: str, directory: Path) -> Any:
    """The acados OCP (model, cost, bounds, options) of ``problem``, exporting its code to ``directory``.

    Parameters
    ----------
    problem : OcpProblem
        The instance.
    name : str
        acados' model name (the prefix of the generated C functions and of the solver library).
    directory : Path
        Folder of the generated code.

    Returns
    -------
    acados_template.AcadosOcp
        Ready for ``AcadosOcpSolver.generate``; its custom update is the control step of :mod:`.codegen`.
    """
    import casadi as ca
    import scipy.linalg as sl

    with contextlib.redirect_stdout(io.StringIO()):
        from acados.acados_template import AcadosModel, AcadosOcp
    s = problem.settings
    x = ca.SX.sym("x", 3)
    u = ca.SX.sym("u", 1)
    p = ca.SX.sym("p", NP)
    F = problem.heun(x, u)
    am = AcadosModel()
    am.name = name
    am.x, am.u, am.p = x, u, p
    am.disc_dyn_expr = F
    am.cost_y_expr = ca.vertcat(x - p[0:3], F - p[4:7], u - p[3], u - p[7])
    am.cost_y_expr_e = x - p[0:3]
    ocp = AcadosOcp()
    ocp.model = am
    ocp.dims.N = problem.N
    ocp.cost.cost_type = "NONLINEAR_LS"
    ocp.cost.cost_type_e = "NONLINEAR_LS"
    # acados' stage cost is dt * 1/2 r' W r, its terminal cost 1/2 r_e' W_e r_e
    ocp.cost.W = sl.block_diag(problem.Q, problem.Q, [[problem.R]], [[problem.R]])
    ocp.cost.yref = np.zeros(8)
    ocp.cost.W_e = 2.0 * problem.P
    ocp.cost.yref_e = np.zeros(3)
    ocp.constraints.x0 = problem.x_rest.copy()
    ocp.constraints.lbu = np.array([0.0])
    ocp.constraints.ubu = np.array([problem.u_max])
    ocp.constraints.idxbu = np.array([0])
    ocp.parameter_values = np.zeros(NP)
    so = ocp.solver_options
    so.tf = problem.N * problem.dt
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
    so.custom_update_filename = SOURCE
    so.custom_update_header_filename = HEADER
    so.custom_update_copy = False
    ocp.code_export_directory = str(directory)
    return ocp
