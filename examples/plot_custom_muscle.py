"""
Write your own muscle model
===========================

The knee model is written once, in SymPy; the Jacobians and the compiled (numba) kernels of the solver, the
NMPC and the simulated leg are derived from it. To try another muscle, you write only its extension torque
[N m] as a function of the knee angle ``theta`` [rad], the angular velocity ``omega`` [rad/s], the activation
``a`` [-] and the parameters. Here the linear recruitment of the chapter's Hill-type model is replaced by a
saturating one, ``tanh(s_k a)``, with a new parameter ``s_k``. We check its derivatives, solve one
open-loop optimal control problem with it, and regulate a simulated leg that has this muscle.
"""

# %%
# The torque, in SymPy
# --------------------
# ``p`` maps every parameter name of a participant (``Fmax`` [N], ``r0`` [m], ``theta_opt`` [rad], ``w``
# [rad], ...) and the model's ``extra_params`` to SymPy symbols. :class:`fesmpc.MuscleModel` generates and
# compiles the kernels of the new model on first use (cached on disk under ``~/.cache/fesmpc``, or
# ``$FESMPC_CACHE_DIR``, so later runs load them). The plot compares the static torque it produces at
# 40 deg with the Hill model's: the tanh muscle reaches most of its force at a low activation.
import math

import matplotlib.pyplot as plt
import numpy as np
import sympy as sp

import fesmpc


def tanh_torque(theta, omega, a, p):
    return p["Fmax"] * p["r0"] * sp.tanh(p["s_k"] * a) * sp.exp(-(((theta - p["theta_opt"]) / p["w"]) ** 2))


TANH = fesmpc.MuscleModel("tanh_recruit", tanh_torque, extra_params=("s_k",))
EXTRA = {"s_k": 3.0}  # [-]

part = fesmpc.load_participant("P1")
tanh_model = fesmpc.KneeModel(part.params, TANH, extra=EXTRA)
hill_model = fesmpc.KneeModel(part.params)  # the chapter's muscle (fesmpc.HILL)

theta_40 = math.radians(40.0)
activation = np.linspace(0.0, 1.0, 101)
fig, ax = plt.subplots(figsize=(6.0, 3.5), layout="constrained")
for model, label in ((hill_model, "Hill (chapter)"), (tanh_model, "tanh recruitment")):
    ax.plot(activation, [model.muscle_torque(theta_40, 0.0, a) for a in activation], label=label)
    a_eq, _ = model.equilibrium(theta_40)
    ax.plot(a_eq, model.muscle_torque(theta_40, 0.0, a_eq), "ko")
ax.set(
    xlabel="activation [-]",
    ylabel="muscle torque at 40 deg [N m]",
    title="static torque; dots: the activation that holds 40 deg",
)
ax.grid(alpha=0.4)
ax.legend()

# %%
# Check the derivatives
# ---------------------
# :func:`fesmpc.check_derivative` compares a Jacobian or gradient with fourth-order central differences.
# First the model's Jacobians ``A = df/dx`` and ``B = df/du`` (SymPy's, compiled) at a state
# ``x = [theta, omega, a]``; then the solver's gradient of the discrete cost ``J(u)`` over the horizon (the
# adjoint of the Heun map), which is what the NMPC descends. Relative errors near 1e-8 and below mean that
# the derivatives are right (finite differences are not more accurate than that).
x = np.array([0.7, 0.3, 0.3])
u = 0.3
A, B = tanh_model.jacobians(x, u)
check_A = fesmpc.check_derivative(lambda x_: tanh_model.rhs(x_, u), A, x)
check_B = fesmpc.check_derivative(lambda u_: tanh_model.rhs(x, u_[0]), B.reshape(3, 1), np.array([u]))
print(f"df/dx: max relative error {check_A.max_rel_error:.2e}, ok: {check_A.ok(1e-6)}")
print(f"df/du: max relative error {check_B.max_rel_error:.2e}, ok: {check_B.ok(1e-6)}")

# the optimal control problem of the NMPC on this model: N = 150 stages of 10 ms, the participant's weights
a_eq, u_eq = tanh_model.equilibrium(theta_40)
P = tanh_model.terminal_weight(theta_40, part.Q, part.R)  # CARE weight of the linearisation at 40 deg
N, dt = 150, 0.01
ocp = fesmpc.OCP(tanh_model, fesmpc.QuadraticCost(part.Q, part.R, P), fesmpc.InputBox(0.0, 1.0), N, dt)
x0 = np.array([tanh_model.rest_angle, 0.0, 0.0])  # at rest, the shank hanging
xdes = np.tile([theta_40, 0.0, a_eq], (N + 1, 1))
udes = np.full(N + 1, u_eq)
solver = fesmpc.GPMSolver(ocp, fesmpc.GradientProjection())
u_trial = np.full(N, 0.2)
check_g = fesmpc.check_derivative(
    lambda u_: solver.cost_and_gradient(x0, xdes, udes, u_)[0],
    lambda u_: solver.cost_and_gradient(x0, xdes, udes, u_)[1],
    u_trial,
)
print(f"dJ/du over {N} stages: max relative error {check_g.max_rel_error:.2e}, ok: {check_g.ok(1e-5)}")

# %%
# One open-loop optimal control problem
# -------------------------------------
# :func:`fesmpc.solve_ocp` solves the OCP to convergence (here with the Barzilai-Borwein step rule, to a
# projected-gradient norm of 1e-8) from rest (the shank hanging, about 90 deg) towards 40 deg over 1.5 s,
# with the per-stage references ``xdes`` (state) and ``udes`` (input) at the equilibrium of 40 deg. The same
# problem on the Hill model is solved beside it. Both move the leg alike (the weights are the same), but
# look at the input: after the first burst the tanh muscle needs about a quarter of the stimulation.
options = fesmpc.GradientProjection(max_iter=20_000, tol=1e-8, step="bb")
hill_a, hill_u = hill_model.equilibrium(theta_40)
hill_ocp = fesmpc.OCP(
    hill_model,
    fesmpc.QuadraticCost(part.Q, part.R, hill_model.terminal_weight(theta_40, part.Q, part.R)),
    fesmpc.InputBox(0.0, 1.0),
    N,
    dt,
)
solutions = {
    "Hill (chapter)": fesmpc.solve_ocp(
        hill_ocp, x0, np.tile([theta_40, 0.0, hill_a], (N + 1, 1)), np.full(N + 1, hill_u), options=options
    ),
    "tanh recruitment": fesmpc.solve_ocp(ocp, x0, xdes, udes, options=options),
}
t = np.arange(N + 1) * dt
fig, (ax_x, ax_u) = plt.subplots(2, 1, sharex=True, figsize=(6.5, 5.0), layout="constrained")
for label, sol in solutions.items():
    ax_x.plot(t, np.degrees(sol.x[:, 0]), label=label)
    ax_u.step(t[:-1], sol.u, where="post", label=label)
    print(f"{label:17s} J = {sol.J:.4f}, {sol.iterations} iterations, {sol.status.name.lower()}")
ax_x.axhline(40.0, color="k", ls="--", lw=1, label="reference")
ax_x.set(ylabel="predicted angle [deg]", title="open-loop optimum from rest")
ax_u.set(xlabel="time [s]", ylabel="stimulation u [-]")
for ax in (ax_x, ax_u):
    ax.grid(alpha=0.4)
    ax.legend()

# %%
# The NMPC on a leg with this muscle
# ----------------------------------
# The controller on its own: :meth:`fesmpc.NMPC.for_participant` with the user model (5 gradient iterations
# per 10 ms step), a :class:`fesmpc.ReferenceTrajectory` (no stimulation before 0.5 s, then 40 deg), and
# a :class:`fesmpc.SimulatedLeg` with the same muscle. Each step the NMPC gets the leg's true state (an ideal
# sensor) and returns the normalised stimulation ``u`` [-], which the participant's stimulation settings
# turn into a current [mA]. With the chapter's weights the leg settles in about 4 s.
n = 800  # 8 s
ctrl = fesmpc.NMPC.for_participant(part, model=tanh_model, iterations=5)
ref = fesmpc.ReferenceTrajectory(
    tanh_model, fesmpc.ReferenceSchedule.from_degrees([(0.0, None), (0.5, 40.0)]), dt, n, ctrl.horizon
)
ctrl.set_reference(ref)
leg = fesmpc.SimulatedLeg(part.params, dt, muscle=TANH, extra=EXTRA)
angle, current = np.empty(n), np.empty(n)
for k in range(n):
    angle[k] = leg.state[0]
    u_k = ctrl.step(leg.state[:3], k)
    current[k] = part.stimulation.current_mA(u_k)
    leg.write(u_k)

t = np.arange(n) * dt
fig, (ax_x, ax_i) = plt.subplots(2, 1, sharex=True, figsize=(6.5, 5.0), layout="constrained")
ax_x.plot(t, np.degrees(angle), label="knee angle")
ax_x.plot(t, np.degrees(ref.theta[:n]), "k--", lw=1, label="reference")
ax_x.set(ylabel="knee angle [deg]", title="NMPC on the tanh-muscle leg")
ax_i.plot(t, current)
ax_i.set(xlabel="time [s]", ylabel="current [mA]")
for ax in (ax_x, ax_i):
    ax.grid(alpha=0.4)
ax_x.legend()
steady = t >= 6.0
print(f"closed loop: RMS error over 6-8 s {np.sqrt(np.mean((np.degrees(angle[steady]) - 40.0) ** 2)):.4f} deg")

plt.show()
