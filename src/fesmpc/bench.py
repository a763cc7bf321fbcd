"""The NMPC benchmark: time per control step and closed-loop cost, against CasADi + IPOPT in the same run.

Problem: the nonlinear model of one participant (P1 by default), N = 50, dt = 10 ms, closed loop of 1200
control steps from rest through references 40 / 20 / 60 / 40 deg (3 s each); the plant is the controller's own
model integrated with RK4 at 1 kHz. For each step rule (adaptive line search, Barzilai-Borwein,
projected Gauss-Newton, and for comparison the BB rule whose first iteration takes the previous control step's
pair, as before its Cauchy start) and 1, 2, 5, 10 iterations per step it measures the time of ``NMPC.step``
(median, 99th percentile) and the closed-loop cost ``sum_k dt * l(x_k, u_k)`` relative to the closed loop of
the converged solver (IPOPT, warm started). Where acados is installed (:mod:`fesmpc.bench_acados`) its
SQP-RTI and 2-iteration SQP run the same OCP and closed loop. Time to accuracy: for each solver, the time per
step of its cheapest setting within +0.5 %, +0.1 %, +0.01 % and +0.001 % of the converged closed loop.
Spread: the measured p99 / median, the solver's own (each step's fastest over the repeats of the
deterministic closed loop) and, timed right after each configuration, that of a fixed-work kernel of the
same median time timed beside every step (:func:`fixed_work_iterations`): the floor the machine puts under
any computation of that length at the same moments.
Every controller here sees the reference over its horizon (``preview=True``), so that the gradient projection
and IPOPT solve the same OCP at every step.
"""

from __future__ import annotations

import gc
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import partial
from typing import Any

import numba
import numpy as np

from .control.gpm import GradientProjection
from .control.nmpc import NMPC
from .control.reference import ReferenceSchedule, ReferenceTrajectory
from .defaults import DT_S, HORIZON
from .model import KneeModel, load_participant
from .plant import SimulatedLeg

__all__ = [
    "BenchConfig",
    "run_benchmark",
    "closed_loop",
    "format_table",
    "step_time_stats",
    "fixed_work_iterations",
    "RULES",
    "ACCURACY_LEVELS",
]

ITERATIONS = (1, 2, 5, 10)
#: The gradient-projection settings benchmarked, by name: the step rule and its options.
RULES: dict[str, dict[str, Any]] = {
    "adaptive": {"step": "adaptive"},
    "bb": {"step": "bb"},
    "newton": {"step": "newton"},
    "bb_pair": {"step": "bb", "bb_first": "pair"},
}
#: Accuracy levels of the time-to-accuracy table: closed-loop cost relative to the converged one.
ACCURACY_LEVELS: tuple[float, ...] = (5e-3, 1e-3, 1e-4, 1e-5)


@dataclass(frozen=True)
class BenchConfig:
    """Benchmark settings.

    Attributes
    ----------
    participant : str
        Participant name (built-in or a .toml path) whose model, weights and limits are benchmarked.
    steps : int
        Closed-loop control steps [-] (10 ms each).
    horizon : int
        Stages N [-].
    ipopt : bool
        Also run CasADi + IPOPT (needs the ``bench`` extra).
    repeats : int
        Closed loops per configuration; timings are pooled over repeats (the first, which may compile, is
        discarded), and each step's fastest over them gives the solver's own spread (:func:`step_time_stats`).
    acados : bool
        Also run acados SQP-RTI and SQP (2 iterations) where it is installed (:mod:`fesmpc.bench_acados`).
    """

    participant: str = "P1"
    steps: int = 1200
    horizon: int = HORIZON
    ipopt: bool = True
    repeats: int = 3
    acados: bool = True


def _problem(cfg: BenchConfig) -> tuple[Any, KneeModel, ReferenceTrajectory]:
    part = load_participant(cfg.participant)
    model = KneeModel(part.params)
    seg = cfg.steps * DT_S / 4
    sched = ReferenceSchedule.from_degrees([(0.0, 40), (seg, 20), (2 * seg, 60), (3 * seg, 40)])
    return part, model, ReferenceTrajectory(model, sched, DT_S, cfg.steps, cfg.horizon)


def closed_loop(
    step: Callable[[np.ndarray, int], float],
    part: Any,
    ref: ReferenceTrajectory,
    steps: int,
    peer_n: int = 0,
) -> dict[str, Any]:
    """Run ``step(x, k) -> u`` against the RK4 plant from rest; return timings [ns], inputs and the cost.

    Parameters
    ----------
    step : callable
        The controller: ``step(x, k)`` with the plant state ``x = [theta, omega, a]`` [rad, rad/s, -] at
        sample ``k`` returns the normalised stimulation [-].
    part : Participant
        The participant whose leg is simulated and whose weights ``Q``, ``R`` score the loop.
    ref : ReferenceTrajectory
        The reference, sampled at 10 ms.
    steps : int
        Control steps to run [-].
    peer_n : int
        If > 0, also time, right after each step, the fixed-work kernel of this length
        (:func:`fixed_work_iterations` calibrates it): returned as ``peer_ns``, the machine's spread at the
        same moments.
    """
    leg = SimulatedLeg(part.params)
    xs = np.zeros((steps, 3))
    us = np.zeros(steps)
    ts = np.zeros(steps)
    n_peer = int(peer_n)
    ps = np.zeros(steps if n_peer > 0 else 0)
    gc_was = gc.isenabled()
    gc.disable()
    try:
        for k in range(steps):
            x = leg.x[:3].copy()
            t0 = time.perf_counter_ns()
            u = step(x, k)
            ts[k] = time.perf_counter_ns() - t0
            if n_peer > 0:
                t0 = time.perf_counter_ns()
                _fixed_work(n_peer, 1.0)
                ps[k] = time.perf_counter_ns() - t0
            leg.write(u)
            xs[k] = x
            us[k] = u
    finally:
        if gc_was:
            gc.enable()
    e = xs - ref.xdes[:steps]
    cost = DT_S * float(np.sum(np.einsum("ki,ij,kj->k", e, part.Q, e) + part.R * (us - ref.udes[:steps]) ** 2))
    return {"t_ns": ts, "u": us, "x": xs, "cost": cost, "peer_ns": ps}


def step_time_stats(t_ns: np.ndarray, steps: int) -> dict[str, float]:
    """Median and 99th percentile of the time per control step [us], as measured and the solver's own.

    Parameters
    ----------
    t_ns : ndarray
        Times of every control step of several repeats of the same closed loop, one after the other [ns].
    steps : int
        Control steps per closed loop [-].

    Returns
    -------
    dict
        ``median_us``, ``p99_us``: over all the steps of all the repeats, as measured. ``solver_median_us``,
        ``solver_p99_us``: over the steps of each step's fastest time across the repeats. The closed loop is
        deterministic, so every repeat computes the same at each step; the minimum drops what the machine
        added (an interrupt, another process) and leaves the solver's own spread (more iterations or trial
        steps after a reference change). With one repeat both are the same.
    """
    t = np.asarray(t_ns, dtype=float)
    if steps < 1 or t.size == 0 or t.size % steps:
        raise ValueError(f"`t_ns` must hold whole closed loops of {steps} steps, got {t.size} times")
    fastest = t.reshape(-1, steps).min(axis=0)
    return {
        "median_us": float(np.median(t) / 1e3),
        "p99_us": float(np.percentile(t, 99) / 1e3),
        "solver_median_us": float(np.median(fastest) / 1e3),
        "solver_p99_us": float(np.percentile(fastest, 99) / 1e3),
    }


@numba.njit(cache=True)
def _fixed_work(n: int, x: float) -> float:
    """``n`` multiply-adds in a dependent chain: the same work on every call, no branch, no memory."""
    for _ in range(n):
        x = x * 0.9999999 + 1e-7
    return x


def fixed_work_iterations(median_us: float) -> int:
    """The length ``n`` of :func:`_fixed_work` that takes ``median_us`` on this machine (calibrated now).

    Timed beside each control step (``closed_loop(..., peer_n=)``), its work is the same on every call, so
    the spread of its times is what the machine adds to any deterministic computation of that length at that
    moment (interrupts, other processes, the hypervisor): the floor under a solver's measured p99 / median.

    Parameters
    ----------
    median_us : float
        The time per call to calibrate to [us] (> 0).
    """
    if not (isinstance(median_us, (int, float)) and math.isfinite(median_us) and median_us > 0):
        raise ValueError(f"`median_us` must be a finite number > 0, got {median_us!r}")
    _fixed_work(10, 1.0)
    probe = 100_000
    per = float(np.median([_timed(lambda: _fixed_work(probe, 1.0)) for _ in range(21)])) / probe  # ns per step
    return max(1, int(round(median_us * 1e3 / per)))


def _peer_stats(peer_ns: np.ndarray, steps: int) -> dict[str, float]:
    """The fixed-work peer's median [us] and p99 / median [-], as measured and, like the solver's own, of each
    step's fastest over the repeats (its floor under that estimator)."""
    st = step_time_stats(peer_ns, steps)
    return {
        "fixed_work_median_us": st["median_us"],
        "fixed_work_p99_over_median": st["p99_us"] / st["median_us"],
        "fixed_work_fastest_p99_over_median": st["solver_p99_us"] / st["solver_median_us"],
    }


def _timed(fn: Callable[[], Any]) -> float:
    t0 = time.perf_counter_ns()
    fn()
    return float(time.perf_counter_ns() - t0)


def _ipopt_loop(cfg: BenchConfig, part: Any, model: KneeModel, ref: ReferenceTrajectory) -> dict[str, Any]:
    from .control.reference_nlp import IpoptOCP

    P = model.terminal_weight(math.radians(40), part.Q, part.R)
    u_max = min(1.0, part.stimulation.u_max)  # the bounds of NMPC.for_participant: the same OCP
    nlp = IpoptOCP(model, N=cfg.horizon, dt=DT_S, Q=part.Q, R=part.R, P=P, u_min=0.0, u_max=u_max, tol=1e-10)
    N = cfg.horizon
    state: dict[str, np.ndarray | None] = {"u": None}

    def step(x: np.ndarray, k: int) -> float:
        xd, ud = ref.window(k)
        prev = state["u"]
        u_init = None if prev is None else np.r_[prev[1:], prev[-1]]
        sol = nlp.solve(x, xd, ud, u_init)
        state["u"] = sol.u
        return float(np.clip(sol.u[0], 0.0, u_max))

    # one cold solve outside the timed loop (building the NLP), then the warm-started loop
    nlp.solve(np.array([model.rest_angle, 0.0, 0.0]), *ref.window(0))
    out = closed_loop(step, part, ref, cfg.steps)
    out["N"] = N
    return out


def _gpm_loop(
    cfg: BenchConfig, part: Any, model: KneeModel, ref: ReferenceTrajectory, options: dict[str, Any], iterations: int
) -> dict[str, Any]:
    """The NMPC's closed loop with one gradient-projection setting, ``cfg.repeats + 1`` times: the first (which
    may compile) calibrates the fixed-work peer timed beside the steps of the others, whose times [ns] are
    pooled (``t_ns``, ``peer_ns``; the rest of the result is the last loop's)."""
    times, peers = [], []
    peer_n = 0
    for rep in range(cfg.repeats + 1):
        ctrl = NMPC.for_participant(
            part, model=model, iterations=iterations, step=options["step"], horizon=cfg.horizon, preview=True
        )
        ctrl.set_method(replace(ctrl.solver.method, **options))
        ctrl.set_reference(ref)
        run = closed_loop(ctrl.step, part, ref, cfg.steps, peer_n)
        if rep > 0:
            times.append(run["t_ns"])
            peers.append(run["peer_ns"])
        else:
            peer_n = fixed_work_iterations(float(np.median(run["t_ns"]) / 1e3))
    run["t_ns"] = np.concatenate(times)
    run["peer_ns"] = np.concatenate(peers)
    return run


def _converged(
    cfg: BenchConfig, part: Any, model: KneeModel, ref: ReferenceTrajectory, say: Callable[[str], None]
) -> tuple[dict[str, Any] | None, float]:
    """IPOPT's figures (None: not asked for; ``skipped`` where CasADi is missing) and the cost of the converged
    closed loop: IPOPT's, warm started, or without it the gradient projection's to tol 1e-8."""
    ipopt = None
    if cfg.ipopt:
        try:
            say("CasADi + IPOPT, warm started")
            ip = _ipopt_loop(cfg, part, model, ref)
            return {**step_time_stats(ip["t_ns"], cfg.steps), "cost": ip["cost"]}, ip["cost"]
        except ImportError as err:
            ipopt = {"skipped": str(err)}
    say("converged closed loop (gradient projection to tol 1e-8)")
    ctrl = NMPC.for_participant(part, model=model, horizon=cfg.horizon, preview=True)
    ctrl.set_method(GradientProjection(max_iter=5000, tol=1e-8, step="bb"))
    ctrl.set_reference(ref)
    return ipopt, closed_loop(ctrl.step, part, ref, cfg.steps)["cost"]


def _gpm_figures(run: dict[str, Any], steps: int, converged_cost: float) -> dict[str, Any]:
    """One gradient-projection setting's figures: its step times [us] and their spread, the fixed-work peer's,
    its closed-loop cost (absolute and relative to the converged one) and how often a bound was active."""
    return {
        **step_time_stats(run["t_ns"], steps),
        **_peer_stats(run["peer_ns"], steps),
        "cost": run["cost"],
        "cost_rel": run["cost"] / converged_cost - 1.0,
        "upper_bound_active_frac": float(np.mean(run["u"] >= 1.0 - 1e-9)),
        "lower_bound_active_frac": float(np.mean(run["u"] <= 1e-9)),
    }


def _acados_figures(
    cfg: BenchConfig,
    part: Any,
    model: KneeModel,
    ref: ReferenceTrajectory,
    say: Callable[[str], None],
    converged_cost: float,
) -> dict[str, dict[str, Any]]:
    """acados SQP-RTI's and 2-iteration SQP's figures, as the gradient projection's (``skipped`` with the
    reason where acados is not installed)."""
    try:
        from .bench_acados import acados_loop, acados_status

        reason = acados_status()
    except ImportError as err:  # pragma: no cover - the module ships with fesmpc
        reason = str(err)
    out: dict[str, dict[str, Any]] = {}
    for mode in ("rti", "sqp2"):
        if reason is not None:
            out[mode] = {"skipped": reason}
            continue
        say(f"acados {mode}")
        # one loop calibrates the fixed-work peer timed beside the steps of the measured ones
        first = acados_loop(replace(cfg, repeats=1), part, model, ref, mode, closed_loop)
        peer_n = fixed_work_iterations(float(np.median(first["t_ns"]) / 1e3))
        ac = acados_loop(cfg, part, model, ref, mode, partial(closed_loop, peer_n=peer_n))
        out[mode] = {
            **step_time_stats(ac["t_ns"], cfg.steps),
            **_peer_stats(ac["peer_ns"], cfg.steps),
            "cost": ac["cost"],
            "cost_rel": ac["cost"] / converged_cost - 1.0,
        }
    return out


def run_benchmark(cfg: BenchConfig = BenchConfig(), progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the benchmark and return the figures (the JSON of ``fesmpc bench --json``).

    Parameters
    ----------
    cfg : BenchConfig
        The settings.
    progress : callable, optional
        Called with a line of text before each configuration.
    """
    part, model, ref = _problem(cfg)
    say = progress or (lambda s: None)
    result: dict[str, Any] = {
        "problem": {
            "participant": cfg.participant,
            "N": cfg.horizon,
            "dt_s": DT_S,
            "steps": cfg.steps,
            "references_deg": [40, 20, 60, 40],
        }
    }
    loops: dict[str, dict[int, dict[str, Any]]] = {}
    for rule, options in RULES.items():
        loops[rule] = {}
        for it in ITERATIONS:
            say(f"gradient projection, {rule} step, {it} iteration(s)")
            loops[rule][it] = _gpm_loop(cfg, part, model, ref, options, it)
    ipopt, converged_cost = _converged(cfg, part, model, ref, say)
    if ipopt is not None:
        result["ipopt"] = ipopt
    result["converged_cost"] = converged_cost
    for rule, runs in loops.items():
        result[rule] = {str(it): _gpm_figures(run, cfg.steps, converged_cost) for it, run in runs.items()}
    if cfg.acados:
        result["acados"] = _acados_figures(cfg, part, model, ref, say, converged_cost)
    result["time_to_accuracy"] = time_to_accuracy(result)
    if "median_us" in result.get("ipopt", {}):
        result["speedup_vs_ipopt"] = {
            str(it): result["ipopt"]["median_us"] / result["adaptive"][str(it)]["median_us"] for it in (2, 5)
        }
        result["speedup_vs_ipopt_bb"] = {
            str(it): result["ipopt"]["median_us"] / result["bb"][str(it)]["median_us"] for it in (2, 5)
        }
    return result


def _settings(res: dict[str, Any]) -> dict[str, list[tuple[str, float, float]]]:
    """Per solver, its settings as ``(label, median_us, cost_rel)``."""
    out: dict[str, list[tuple[str, float, float]]] = {}
    for rule in RULES:
        if rule == "bb_pair":
            continue
        out[f"fesmpc {rule}"] = [(f"{it} it", r["median_us"], r["cost_rel"]) for it, r in res.get(rule, {}).items()]
    for mode, r in res.get("acados", {}).items():
        if "median_us" in r:
            out.setdefault("acados", []).append((mode, r["median_us"], r["cost_rel"]))
    if "median_us" in res.get("ipopt", {}):
        out["ipopt"] = [("converged", res["ipopt"]["median_us"], 0.0)]
    return out


def time_to_accuracy(res: dict[str, Any]) -> dict[str, dict[str, dict[str, Any]]]:
    """For each accuracy level and solver, the cheapest setting (median time per step) within it.

    Parameters
    ----------
    res : dict
        The figures of :func:`run_benchmark` so far (its rules, ``ipopt`` and ``acados`` entries).

    Returns
    -------
    dict
        ``{"+0.5%": {solver: {"setting", "median_us", "cost_rel"} or None}, ...}`` for :data:`ACCURACY_LEVELS`.
    """
    table: dict[str, dict[str, dict[str, Any]]] = {}
    for level in ACCURACY_LEVELS:
        row: dict[str, Any] = {}
        for solver, settings in _settings(res).items():
            ok = [s for s in settings if s[2] <= level]
            best = min(ok, key=lambda s: s[1]) if ok else None
            row[solver] = None if best is None else {"setting": best[0], "median_us": best[1], "cost_rel": best[2]}
        table[f"+{level * 100:g}%"] = row
    return table


def format_table(res: dict[str, Any]) -> str:
    """Human-readable table of :func:`run_benchmark`'s figures.

    Parameters
    ----------
    res : dict
        The result of :func:`run_benchmark` (its ``problem`` entry names the participant benchmarked).
    """
    prob = res["problem"]
    lines = [
        f"{prob['participant']} nonlinear, N = {prob['N']}, {prob['steps']} closed-loop steps through 40/20/60/40 deg",
        "p99/med: as measured; fixed: the same of a fixed-work kernel of the same median timed beside each step",
        "(what the machine alone adds); solver: p99/med of each step's fastest over the repeats (the solver's own",
        "spread; the fixed-work kernel's under the same estimator is given below the table)",
        f"{'step rule':<10} {'iter':>4} {'median [us]':>12} {'p99 [us]':>10} {'p99/med':>8} {'fixed':>6} "
        f"{'solver':>7} {'cost rel.':>10}",
    ]
    for rule in RULES:
        for it, r in res.get(rule, {}).items():
            lines.append(
                f"{rule:<10} {it:>4} {r['median_us']:>12.1f} {r['p99_us']:>10.1f} "
                f"{r['p99_us'] / r['median_us']:>8.2f} {r['fixed_work_p99_over_median']:>6.2f} "
                f"{r['solver_p99_us'] / r['solver_median_us']:>7.2f} {r['cost_rel']:>+10.2%}"
            )
    floor = [r["fixed_work_fastest_p99_over_median"] for rule in RULES for r in res.get(rule, {}).values()]
    if floor:
        lines.append(
            f"fixed-work kernel, each step's fastest over the repeats: p99/med {min(floor):.2f}-{max(floor):.2f}"
        )
    ip = res.get("ipopt", {})
    if "median_us" in ip:
        lines.append(f"{'IPOPT':<10} {'':>4} {ip['median_us']:>12.1f} {ip['p99_us']:>10.1f}")
        s = res["speedup_vs_ipopt"]
        lines.append(f"speed-up vs IPOPT (adaptive): {s['2']:.0f}x at 2 iterations, {s['5']:.0f}x at 5")
        s = res["speedup_vs_ipopt_bb"]
        lines.append(f"speed-up vs IPOPT (BB):       {s['2']:.0f}x at 2 iterations, {s['5']:.0f}x at 5")
    elif ip:
        lines.append(f"IPOPT: {ip['skipped']}")
    for mode, r in res.get("acados", {}).items():
        if "median_us" in r:
            lines.append(
                f"{'acados ' + mode:<10} {'':>4} {r['median_us']:>12.1f} {r['p99_us']:>10.1f} "
                f"{r['p99_us'] / r['median_us']:>8.2f} {r['fixed_work_p99_over_median']:>6.2f} "
                f"{r['solver_p99_us'] / r['solver_median_us']:>7.2f} {r['cost_rel']:>+10.5%}"
            )
        else:
            lines.append(f"acados {mode}: {r['skipped']}")
    tta = res.get("time_to_accuracy", {})
    if tta:
        solvers = list(next(iter(tta.values())))
        lines.append("time to accuracy: median us per step of the cheapest setting within the level")
        lines.append(f"{'level':<10}" + "".join(f"{s:>22}" for s in solvers))
        for level, row in tta.items():
            cells = ["-" if row[s] is None else f"{row[s]['median_us']:.1f} ({row[s]['setting']})" for s in solvers]
            lines.append(f"{level:<10}" + "".join(f"{c:>22}" for c in cells))
    lines.append("chapter (Simulink, 2014): 2.0 ms average per step")
    return "\n".join(lines)
