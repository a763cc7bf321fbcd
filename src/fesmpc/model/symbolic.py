"""The knee–quadriceps dynamics written once, symbolically.

This is the single definition of the model. The compiled right-hand sides and their Jacobians
(:mod:`fesmpc.model.codegen`), the CasADi expressions used by the reference NLP solver, and the tests all
derive from it, so a new muscle model is added by writing its torque once (see :class:`MuscleModel`).

State ``x = [theta, omega, a]`` (knee flexion angle [rad], angular velocity [rad/s], activation [-]) or,
with the fatigue state, ``[theta, omega, a, mu]`` (fitness [-]). Input ``u``: normalised stimulation [-].
The hybrid model (``motor=True``) has a second input, the knee motor's torque command ``u_m`` [N m, positive
extends the knee], and with a torque lag (``motor_lag=True``) a last state, the applied motor torque
``tau_mot`` [N m].
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, TypeAlias

import numpy as np

from ..errors import InputError
from .motor import MOTOR_PARAM_NAMES
from .params import PARAM_NAMES

if TYPE_CHECKING:
    import sympy as sp

__all__ = ["MuscleModel", "HILL", "SIGMOID", "knee_dynamics", "SymbolicModel", "DISTURBANCE_PARAMS"]

#: Parameters an observer may estimate as disturbances, in the order the generated ``fjacd`` kernels give their
#: derivatives: the torque offset on the knee ``tau_d`` [N m] and the fitness ``mu`` [-] (a parameter of the
#: 3-state model only: in the 4-state model it is the fourth state).
DISTURBANCE_PARAMS: tuple[str, ...] = ("tau_d", "mu")

# SymPy is imported where an expression is built, not with the module: a session runs the compiled kernels of the
# built-in model and never builds one, and importing SymPy is a third of its start-up.
TorqueFn: TypeAlias = "Callable[[sp.Symbol, sp.Symbol, sp.Symbol, Mapping[str, sp.Symbol]], sp.Expr]"


@dataclass(frozen=True)
class MuscleModel:
    """A muscle model: the extension torque it produces at the knee.

    Parameters
    ----------
    name : str
        Identifier; also the name of the generated kernel module (``[a-z_][a-z0-9_]*``).
    torque : callable
        ``torque(theta, omega, a, p) -> sympy.Expr``: the extension torque [N m] produced at activation ``a``,
        where ``p`` maps every name in ``fesmpc.model.params.PARAM_NAMES`` (and ``extra_params``) to a
        SymPy symbol. It is multiplied by the fitness ``mu`` and enters ``omega_dot`` with a minus sign
        (quadriceps torque extends the knee).
    extra_params : tuple of str
        Names of additional parameters the torque uses; they are appended to the parameter vector.
    """

    name: str
    torque: TorqueFn
    extra_params: tuple[str, ...] = field(default=())

    def extra_vector(self, extra: Mapping[str, float] | None) -> np.ndarray:
        """The values of :attr:`extra_params`, in order, to append to the parameter vector.

        Parameters
        ----------
        extra : mapping of str to float, or None
            A value for each name in :attr:`extra_params` (units as the torque uses them).

        Raises
        ------
        InputError
            If a name is missing or unknown, or a value is not finite.
        """
        extra = dict(extra or {})
        missing = set(self.extra_params) - set(extra)
        unknown = set(extra) - set(self.extra_params)
        if missing or unknown:
            raise InputError(
                f"muscle model {self.name!r} needs extra parameters {sorted(self.extra_params)}; "
                f"missing {sorted(missing)}, unknown {sorted(unknown)}"
            )
        values = np.array([float(extra[n]) for n in self.extra_params], dtype=np.float64)
        if not np.all(np.isfinite(values)):
            raise InputError(f"extra parameters of muscle model {self.name!r} must be finite, got {extra}")
        return values


def _hill_torque(theta: sp.Symbol, omega: sp.Symbol, a: sp.Symbol, p: Mapping[str, sp.Symbol]) -> sp.Expr:
    import sympy as sp

    f_length = sp.exp(-(((theta - p["theta_opt"]) / p["w"]) ** 2))
    f_velocity = 1 + p["c1"] * sp.tanh(p["c2"] * omega)
    moment_arm = p["r0"] + p["r1"] * theta + p["r2"] * theta**2
    return a * p["Fmax"] * f_length * f_velocity * moment_arm


def _sigmoid_torque(theta: sp.Symbol, omega: sp.Symbol, a: sp.Symbol, p: Mapping[str, sp.Symbol]) -> sp.Expr:
    # A phenomenological recruitment curve in activation on the Hill force-length/moment-arm geometry:
    # torque saturates smoothly with activation (steepness s_k, midpoint s_a).
    import sympy as sp

    s = 1 / (1 + sp.exp(-p["s_k"] * (a - p["s_a"]))) - 1 / (1 + sp.exp(p["s_k"] * p["s_a"]))
    f_length = sp.exp(-(((theta - p["theta_opt"]) / p["w"]) ** 2))
    moment_arm = p["r0"] + p["r1"] * theta + p["r2"] * theta**2
    return s * p["Fmax"] * f_length * moment_arm


#: The chapter's Hill-type quadriceps (force-length, force-velocity, moment arm).
HILL = MuscleModel("hill", _hill_torque)
#: Example of a user muscle model: sigmoid recruitment on the same geometry (no force-velocity term).
SIGMOID = MuscleModel("sigmoid", _sigmoid_torque, extra_params=("s_k", "s_a"))


@dataclass(frozen=True)
class SymbolicModel:
    """Symbolic right-hand side ``f(x, u; p)`` and its Jacobians.

    Attributes
    ----------
    states : tuple of Symbol
        ``theta, omega, a`` (and ``mu`` with the fatigue state).
    u : Symbol
        Normalised stimulation.
    params : tuple of Symbol
        Parameter symbols in the order of the parameter vector.
    f : Matrix
        Right-hand side.
    A, B : Matrix
        ``df/dx`` and ``df/du`` (``B`` has a column per input, in the order of ``inputs``).
    muscle_torque : Expr
        The muscle model's torque.
    inputs : tuple of Symbol
        The inputs: ``(u,)``, or ``(u, u_m)`` for the hybrid model (``u_m`` the motor torque command [N m]).
    """

    states: tuple[sp.Symbol, ...]
    u: sp.Symbol
    params: tuple[sp.Symbol, ...]
    f: sp.Matrix
    A: sp.Matrix  # df/dx
    B: sp.Matrix  # df/du
    muscle_torque: sp.Expr
    inputs: tuple[sp.Symbol, ...] = ()


def knee_dynamics(
    muscle: MuscleModel = HILL, *, fatigue_state: bool = False, motor: bool = False, motor_lag: bool = False
) -> SymbolicModel:
    """Build the symbolic knee dynamics for ``muscle``.

    Parameters
    ----------
    muscle : MuscleModel
        Source of the quadriceps torque.
    fatigue_state : bool
        If True the state has a fourth entry, the fitness ``mu`` with Riener-type dynamics
        ``mu_dot = (mu_min - mu) a fat_rate + (1 - mu) (1 - a) rec_rate``; otherwise ``mu`` is a parameter.
    motor : bool
        The hybrid knee: a second input ``u_m``, the motor's torque command [N m] (positive extends the knee,
        as the muscle does), with the parameters of :data:`~fesmpc.model.motor.MOTOR_PARAM_NAMES` appended
        after the muscle's: the reflected rotor inertia ``J_mot`` adds to the shank's, the friction ``B_mot``
        to its viscous moment.
    motor_lag : bool
        With ``motor``: the applied torque ``tau_mot`` is a last state following the command with a first-order
        lag, ``tau_mot_dot = (u_m - tau_mot) mot_rate``; without, the command is applied as it is.
    """
    import sympy as sp

    if motor_lag and not motor:
        raise InputError("motor_lag needs motor=True")
    names = PARAM_NAMES + tuple(muscle.extra_params) + (MOTOR_PARAM_NAMES if motor else ())
    psyms = tuple(sp.Symbol(f"p_{n}", real=True) for n in names)
    p = dict(zip(names, psyms))
    theta, omega, a, mu_s = sp.symbols("theta omega a mu", real=True)
    u = sp.Symbol("u", real=True)
    mu = mu_s if fatigue_state else p["mu"]

    tau_g = p["m"] * p["g"] * p["l"] * sp.cos(theta)
    tau_e = -p["k1"] * sp.exp(-p["k2"] * theta) * (theta - p["k3"])
    tau_v = -p["B1"] * sp.tanh(p["B2"] * omega) - p["B3"] * omega
    tau_load = p["m_load"] * p["g"] * p["L_load"] * sp.cos(theta)
    tau_m = muscle.torque(theta, omega, a, p)
    inertia = p["J"] + p["m_load"] * p["L_load"] ** 2
    inputs: tuple[sp.Symbol, ...] = (u,)
    tau_motor: sp.Expr = sp.Integer(0)
    tau_lag = sp.Symbol("tau_mot", real=True)
    if motor:
        u_m = sp.Symbol("u_m", real=True)
        inputs = (u, u_m)
        inertia = inertia + p["J_mot"]
        tau_v = tau_v - p["B_mot"] * omega
        tau_motor = tau_lag if motor_lag else u_m
    omega_dot = (tau_g + tau_e + tau_v - mu * tau_m - tau_motor + tau_load + p["tau_d"]) / inertia
    a_dot = (u - a) / p["Ta"]
    exprs = [omega, omega_dot, a_dot]
    states: tuple[sp.Symbol, ...] = (theta, omega, a)
    if fatigue_state:
        exprs.append((p["mu_min"] - mu_s) * a * p["fat_rate"] + (1 - mu_s) * (1 - a) * p["rec_rate"])
        states = states + (mu_s,)
    if motor_lag:
        exprs.append((inputs[1] - tau_lag) * p["mot_rate"])
        states = states + (tau_lag,)
    f = sp.Matrix(exprs)
    return SymbolicModel(
        states=states,
        u=u,
        params=psyms,
        f=f,
        A=f.jacobian(sp.Matrix(states)),
        B=f.jacobian(sp.Matrix(list(inputs))),
        muscle_torque=tau_m,
        inputs=inputs,
    )
