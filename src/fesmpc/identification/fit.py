"""The staged fit: passive (pendulum), active (isometric tests, with the electromechanical delay), dynamic
(force-velocity), a joint refinement of all of them, then fatigue.

Every stage is a bounded, scaled :func:`scipy.optimize.least_squares` on the package's own simulation of the
tests (:mod:`~fesmpc.identification.predict`). After each stage the covariance is checked for parameters the
data cannot tell apart: a pair correlated beyond ``FitOptions.collinearity``, or a relative standard error
beyond ``FitOptions.max_relative_se``. The first parameter of :data:`FIXABLE` involved is then fixed at the
template participant's value (the stated literature value) and the stage refitted, until none is left; the
parameters it was correlated with are marked as fitted *conditionally* on it. A parameter that ends on a
bound (the saturation current at the top of the staircase: saturation never reached) is reported as such.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..defaults import DT_S
from ..errors import InputError
from ..model import KneeParams, Participant, load_participant
from .anthropometry import SegmentInputs
from .data import BatteryData, BatteryDataError
from .predict import MODEL_FIELDS, nuisance_test, release_start, tare_name, torque_baseline
from .problem import ACTIVE, DYNAMIC, FATIGUE, PASSIVE, Covariance, Problem, SimulationCounter
from .result import IdentificationResult, ParameterEstimate

__all__ = ["FitOptions", "identify", "FIXABLE", "BOUNDS"]

#: Parameters that may be fixed at the template's (literature) value when the data cannot determine them,
#: in the order they are fixed.
FIXABLE: tuple[str, ...] = ("k2", "B2", "c2", "mu_min", "k3", "c1", "B1", "w")

#: Physical bounds of the fitted parameters (SI units; the currents' bounds come from the data).
BOUNDS: dict[str, tuple[float, float]] = {
    "k1": (0.0, 60.0),
    "k2": (0.1, 8.0),
    "k3": (0.0, 2.5),
    "B1": (0.0, 5.0),
    "B2": (0.5, 50.0),
    "B3": (0.0, 20.0),
    "Fmax": (100.0, 6000.0),
    "theta_opt": (0.0, 2.0),
    "w": (0.2, 3.0),
    "Ta": (0.02, 1.0),
    "c1": (0.0, 0.95),
    "c2": (0.1, 20.0),
    "mu_min": (0.01, 1.0),
    "T_fat": (5.0, 3000.0),
    "T_rec": (5.0, 3000.0),
}
_ANGLE_SIGMA = math.radians(0.05)  # first guesses of the channels' noise (refined after each stage)
_TORQUE_SIGMA = 0.2


@dataclass(frozen=True)
class FitOptions:
    """Settings of :func:`identify`.

    Attributes
    ----------
    segment : SegmentInputs or None
        Shank-foot mass, centre of mass and inertia (inputs, not fitted); None: the template's.
    template : str or Participant
        Starting values, the literature values of parameters the data cannot determine, and the weights,
        PID gains and mismatch profile copied into the file (default P1).
    substeps : int
        RK4 substeps per 10 ms sample of the model (5: 2 ms, also the delay's resolution).
    max_delay_s : float
        Largest electromechanical delay searched [s].
    collinearity : float
        Absolute correlation from which two parameters count as not separately identifiable (whatever their
        standard errors).
    max_relative_se : float
        Relative standard error from which a parameter counts as not determined by the data.
    report_correlation : float
        Absolute correlation from which a pair is reported as nearly collinear (in the test that fitted it
        and in the final fit), and from which a parameter correlated with a fixed one is marked as fitted
        conditionally on it.
    joint : bool
        Refine all stages' parameters together at the end.
    loss, f_scale
        Robust loss of the joint and fatigue fits (``scipy.optimize.least_squares``), in noise units.
    name : str
        Name of the fitted participant.
    sparse_jacobian : bool
        Re-simulate only the tests a parameter acts on when differencing (False: all of them; the same fit,
        slower: the benchmark's peer).
    """

    segment: SegmentInputs | None = None
    template: str | Participant = "P1"
    substeps: int = 5
    max_delay_s: float = 0.1
    collinearity: float = 0.995
    max_relative_se: float = 0.25
    report_correlation: float = 0.95
    joint: bool = True
    loss: str = "soft_l1"
    f_scale: float = 3.0
    name: str = "fitted"
    sparse_jacobian: bool = True

    def __post_init__(self) -> None:
        if not (isinstance(self.substeps, int) and 1 <= self.substeps <= 50):
            raise InputError(f"`substeps` must be an integer in [1, 50], got {self.substeps!r}")
        if not 0.0 <= self.max_delay_s <= 0.3:
            raise InputError(f"`max_delay_s` must be in [0, 0.3] s, got {self.max_delay_s!r}")
        if not 0.5 < self.collinearity < 1.0:
            raise InputError(f"`collinearity` must be in (0.5, 1), got {self.collinearity!r}")
        if not self.max_relative_se > 0:
            raise InputError(f"`max_relative_se` must be > 0, got {self.max_relative_se!r}")


@dataclass
class _State:
    battery: BatteryData
    opts: FitOptions
    template: Participant
    values: dict[str, float]
    bounds: dict[str, tuple[float, float]]
    scale: dict[str, float]
    sigma: dict[str, float]
    counter: SimulationCounter
    delay_s: float = 0.0
    fixed: dict[str, str] = field(default_factory=dict)  # name -> why it was fixed
    conditional: dict[str, str] = field(default_factory=dict)  # name -> which fixed parameter it depends on
    pinned: set[str] = field(default_factory=set)  # fixed by a stage, determined by the joint fit
    # (tests, a, b, correlation) of each stage's first fit
    collinear: list[tuple[str, str, str, float]] = field(default_factory=list)
    undetermined: dict[str, str] = field(default_factory=dict)  # flagged, nothing to fix it at: name -> why

    def problem(self, free: list[str], tests: tuple[str, ...]) -> Problem:
        return Problem(
            self.battery,
            self.values,
            free,
            tests,
            self.bounds,
            self.scale,
            self.sigma,
            self.delay_s,
            self.opts.substeps,
            self.counter,
            self.opts.sparse_jacobian,
        )


def _initial_values(battery: BatteryData, template: Participant, segment: SegmentInputs) -> dict[str, float]:
    v = {n: float(getattr(template.params, n)) for n in MODEL_FIELDS}
    v.update(m=segment.m, l=segment.l, J=segment.J, m_load=0.0)
    v["I_thr_mA"], v["I_sat_mA"] = template.stimulation.I_thr_mA, template.stimulation.I_sat_mA
    for i, p in enumerate(battery["pendulum"].phases):
        if p.setup == "release":
            v[f"theta0[{i}]"] = float(p.theta[release_start(p.theta)])
            v[f"omega0[{i}]"] = 0.0
    for test, td in battery.tests.items():
        for i, p in enumerate(td.phases):
            if p.setup == "locked":
                v[tare_name(test, i)] = torque_baseline(p, td.dt)
    return v


def _recruitment_levels(battery: BatteryData) -> tuple[np.ndarray, np.ndarray]:
    """The staircase's levels [mA] and the mean torque of the second half of each [N m]."""
    td = battery["recruitment"]
    levels, torques = [], []
    for p in td.phases:
        if p.setup != "locked":
            continue
        base = torque_baseline(p, td.dt)
        c = p.current_mA
        edges = np.flatnonzero(np.diff(np.concatenate([[0.0], c, [0.0]])) != 0)
        for a, b in zip(edges[:-1], edges[1:]):
            if c[a] > 0:
                half = a + (b - a) // 2
                levels.append(float(np.max(c[a:b])))
                torques.append(float(np.mean(p.torque[half:b])) - base)
    if len(levels) < 4:
        raise InputError(f"{td.source}: the recruitment test has {len(levels)} current levels; the fit needs >= 4")
    return np.array(levels), np.array(torques)


def _current_bounds(state: _State) -> None:
    """Bounds of threshold and saturation from the staircase (threshold below the first level with a fifth
    of the top torque, saturation above the last with four fifths; saturation at most the top) and a first
    guess of both and of the strength."""
    levels, torques = _recruitment_levels(state.battery)
    top = float(levels.max())
    tmax = float(torques.max())
    src = state.battery["recruitment"].source
    noise = state.sigma.get("recruitment", _TORQUE_SIGMA)
    if not tmax > 10 * noise:
        raise BatteryDataError(
            f"{src}: the torque rose by at most {tmax:.3g} N m with the current in the recruitment "
            f"test, not clearly above the load cell's noise (~{noise:.2g} N m): is the torque "
            "channel connected, the arm locked, the current reaching the muscle?"
        )
    low = float(levels[np.argmax(torques > 0.2 * tmax)])
    below = levels[(torques < 0.8 * tmax) & (levels > low)]
    high = float(below.max()) if below.size else low
    if not low < top:
        raise BatteryDataError(
            f"{src}: only the top level of the staircase ({top:g} mA) moved the muscle: the "
            "threshold is not bracketed (start the staircase lower or step it finer)"
        )
    high = min(max(high, low + 1e-3), top - 1e-3)
    state.bounds["I_thr_mA"] = (0.0, low)
    state.bounds["I_sat_mA"] = (high, top)
    v = state.values
    above = torques > 0.05 * tmax
    slope, icpt = (
        np.polyfit(levels[above & (torques < 0.9 * tmax)], torques[above & (torques < 0.9 * tmax)], 1)
        if np.sum(above & (torques < 0.9 * tmax)) >= 2
        else (tmax / top, 0.0)
    )
    thr = float(np.clip(-icpt / slope if slope > 0 else low / 2, 0.0, low - 1e-3))
    v["I_thr_mA"], v["I_sat_mA"] = thr, top
    p = KneeParams(**{k: v[k] for k in MODEL_FIELDS})
    angle = float(np.median(state.battery["recruitment"].phases[0].theta))
    gain = math.exp(-(((angle - p.theta_opt) / p.w) ** 2)) * (p.r0 + p.r1 * angle + p.r2 * angle**2)
    v["Fmax"] = float(np.clip(tmax / gain, *BOUNDS["Fmax"]))


def _flagged(cov: Covariance, names: list[str], values: dict[str, float], opts: FitOptions) -> dict[str, str]:
    """Parameters the data do not determine: ``name -> reason``."""
    out: dict[str, str] = {}
    if len(names) >= 2:
        corr = cov.correlation(names)
        for i, a in enumerate(names):
            for j, b in enumerate(names):
                if i != j and abs(corr[i, j]) >= opts.collinearity:
                    out.setdefault(a, f"correlation with {b} {corr[i, j]:+.3f}")
    se = cov.se
    for n in names:
        if not (math.isfinite(se[n]) and se[n] > 0):
            out.setdefault(n, "the data do not depend on it (no standard error)")
            continue
        rel = se[n] / max(abs(values[n]), 1e-12)
        if rel >= opts.max_relative_se:
            out.setdefault(n, f"relative standard error {100 * rel:.0f} %")
    return out


def _nuisance_of(name: str, tests: tuple[str, ...]) -> bool:
    """Whether ``name`` is a nuisance parameter (a release's initial state, a load cell's tare) of ``tests``."""
    return nuisance_test(name) in tests


def _record_collinear(state: _State, cov: Covariance, params: list[str], tests: tuple[str, ...]) -> None:
    """Keep the nearly collinear pairs of a stage's fit with every parameter free (for the report)."""
    if len(params) < 2:
        return
    corr = cov.correlation(params)
    label = "joint" if len(tests) > 3 else "+".join(tests)
    for i, a in enumerate(params):
        for j in range(i + 1, len(params)):
            if abs(corr[i, j]) >= state.opts.report_correlation:
                state.collinear.append((label, a, params[j], float(corr[i, j])))


def _stage(
    state: _State, free: list[str], tests: tuple[str, ...], *, loss: str = "linear", reopen: bool = False
) -> Covariance:
    """Fit ``free`` to ``tests``, fixing undeterminable parameters one at a time; returns the covariance.
    With ``reopen`` the parameters earlier stages fixed are fitted again (another test may pin them)."""
    nuisance = [n for n in state.values if _nuisance_of(n, tests)]
    for n in free:  # a bound, and whether the data determine it, are decided again by every stage
        if state.fixed.get(n) == "bound":
            del state.fixed[n]
        state.undetermined.pop(n, None)
    if reopen:
        for n in free:
            if n in state.fixed and state.fixed[n] != "bound":
                del state.fixed[n]
                state.pinned.add(n)
        for n in [c for c, f in state.conditional.items() if f in free]:
            del state.conditional[n]
    free = [n for n in free if n not in state.fixed]
    first = True
    while True:
        prob = state.problem(free + nuisance, tests)
        prob.solve(loss=loss, f_scale=state.opts.f_scale)
        bound = [n for n in prob.at_bound() if n not in nuisance]
        cov = prob.covariance(exclude=tuple(bound))
        params = [n for n in free if n not in bound]
        if first:
            _record_collinear(state, cov, params, tests)
            first = False
        flags = _flagged(cov, params, state.values, state.opts)
        flags.update({n: "it ran to its bound" for n in bound if n in FIXABLE})
        fixable = [n for n in FIXABLE if n in flags]
        if not fixable:
            for n in bound:
                state.fixed.setdefault(n, "bound")
            for n, why in flags.items():  # flagged, but without a stated value to fix it at: said so
                if n not in bound:
                    state.undetermined[n] = why
            for t in tests:
                state.sigma[t] = cov.sigma[t]
            return cov
        name = fixable[0]
        reason = flags[name]
        state.fixed[name] = (
            f"not identifiable from the {', '.join(tests)} data ({reason}); fixed at the template's value"
        )
        state.values[name] = float(getattr(state.template.params, name))
        if name in params and len(params) >= 2:  # the parameters it was collinear with are now fitted given its value
            row = cov.correlation(params)[params.index(name)]
            for other, r in zip(params, row):
                if other != name and abs(r) >= state.opts.report_correlation:
                    state.conditional.setdefault(other, name)
        free.remove(name)


def _fit_delay(state: _State) -> None:
    """Electromechanical delay by a grid search of the activation test's cost, with the activation time
    constant and the strength refitted at each delay: every 10 ms up to ``max_delay_s``, then every model
    substep (2 ms) within 10 ms of the best."""
    h = DT_S / state.opts.substeps
    start = dict(state.values)
    costs: dict[float, tuple[float, dict[str, float]]] = {}

    def cost(d: float) -> float:
        d = round(d / h) * h
        if d not in costs:
            state.values.clear()
            state.values.update(start)
            state.delay_s = d
            costs[d] = (state.problem(["Ta", "Fmax"], ("activation",)).solve(max_nfev=20), dict(state.values))
        return costs[d][0]

    coarse = np.arange(0.0, state.opts.max_delay_s + 1e-12, DT_S)
    best = min(coarse, key=cost)
    for d in np.arange(max(0.0, best - DT_S), min(state.opts.max_delay_s, best + DT_S) + 1e-12, h):
        cost(float(d))
    d_best = min(costs, key=lambda d: costs[d][0])
    state.values.clear()
    state.values.update(costs[d_best][1])
    state.delay_s = d_best


def identify(battery: BatteryData, options: FitOptions | None = None) -> IdentificationResult:
    """Fit a participant to a battery's data.

    Parameters
    ----------
    battery : BatteryData
        The tests (:func:`~fesmpc.identification.data.load_battery`).
    options : FitOptions, optional
        Segment inputs, template, tolerances.
    """
    opts = options or FitOptions()
    t0 = time.perf_counter()
    template = opts.template if isinstance(opts.template, Participant) else load_participant(opts.template)
    segment = opts.segment or SegmentInputs(
        template.params.m, template.params.l, template.params.J, source=f"template {template.name}"
    )
    values = _initial_values(battery, template, segment)
    scale = {n: max(abs(values.get(n, 1.0)), 0.1) for n in (*PASSIVE, *ACTIVE, *DYNAMIC, *FATIGUE)}
    bounds = dict(BOUNDS)
    for n in values:
        if nuisance_test(n) is not None:
            kind = n[: n.index("[")]
            scale[n] = {"theta0": 0.1, "omega0": 0.5, "tare": 0.1}[kind]
            bounds[n] = {"theta0": (-0.5, 2.5), "omega0": (-10.0, 10.0), "tare": (-100.0, 100.0)}[kind]
    sigma = {t: (_ANGLE_SIGMA if t in ("pendulum", "dynamic") else _TORQUE_SIGMA) for t in battery.tests}
    state = _State(battery, opts, template, values, bounds, scale, sigma, SimulationCounter())
    stages: dict[str, Covariance] = {}
    stages["passive"] = _stage(state, list(PASSIVE), ("pendulum",))
    _current_bounds(state)
    iso = ("recruitment", "force_angle", "activation")
    _stage(state, list(ACTIVE), iso)
    _fit_delay(state)
    stages["active"] = _stage(state, list(ACTIVE), iso)
    stages["dynamic"] = _stage(state, list(DYNAMIC), ("dynamic",))
    main = ("pendulum", *iso, "dynamic")
    if opts.joint:
        joint_free = [n for n in (*PASSIVE, *ACTIVE, *DYNAMIC) if state.fixed.get(n) != "bound"]
        stages["joint"] = _stage(state, joint_free, main, loss=opts.loss, reopen=True)
    if "fatigue" in battery:
        state.sigma["fatigue"] = state.sigma["activation"]
        stages["fatigue"] = _stage(state, list(FATIGUE), ("fatigue",), loss=opts.loss)
    return _result(state, stages, segment, time.perf_counter() - t0)


def _result(
    state: _State, stages: dict[str, Covariance], segment: SegmentInputs, elapsed: float
) -> IdentificationResult:
    final = [stages["joint"]] if "joint" in stages else [stages["passive"], stages["active"], stages["dynamic"]]
    if "fatigue" in stages:
        final.append(stages["fatigue"])
    se: dict[str, float] = {}
    for c in final:
        se.update(c.se)
    estimates: dict[str, ParameterEstimate] = {}
    for n in ("J", "m", "l"):
        estimates[n] = ParameterEstimate(n, state.values[n], None, "input", segment.source)
    fitted = (*PASSIVE, *ACTIVE, *DYNAMIC) + (FATIGUE if "fatigue" in stages else ())
    for n in fitted:
        why = state.fixed.get(n)
        if why == "bound":
            lo, hi = state.bounds[n]
            side = "upper" if state.values[n] >= (lo + hi) / 2 else "lower"
            note = (
                "at the top of the staircase: saturation not reached below it, so u = 1 there"
                if n == "I_sat_mA" and side == "upper"
                else f"on its {side} bound [{lo:g}, {hi:g}]"
            )
            estimates[n] = ParameterEstimate(n, state.values[n], None, "bound", note)
        elif why is not None:
            estimates[n] = ParameterEstimate(n, state.values[n], None, "fixed", why)
        elif n in state.undetermined:
            estimates[n] = ParameterEstimate(
                n,
                state.values[n],
                se.get(n),
                "undetermined",
                f"fitted, but the data do not determine it ({state.undetermined[n]})",
            )
        elif n in state.conditional:
            estimates[n] = ParameterEstimate(
                n,
                state.values[n],
                se.get(n),
                "conditional",
                f"fitted with {state.conditional[n]} fixed (they are collinear in these data)",
            )
        else:
            note = "not determined by its own test; pinned by the joint fit of all tests" if n in state.pinned else ""
            estimates[n] = ParameterEstimate(n, state.values[n], se.get(n), "measured", note)
    for n in ("r0", "r1", "r2"):
        estimates[n] = ParameterEstimate(
            n,
            state.values[n],
            None,
            "template",
            "moment arm from the template (literature): the force-angle test measures "
            "force-length and moment arm only as their product",
        )
    if "fatigue" not in stages:
        for n in FATIGUE:
            estimates[n] = ParameterEstimate(n, state.values[n], None, "template", "no fatigue test in the battery")
    main = final[0]
    names = [n for n in main.names if nuisance_test(n) is None]
    return IdentificationResult(
        name=state.opts.name,
        estimates=estimates,
        values=dict(state.values),
        delay_s=state.delay_s,
        delay_resolution_s=DT_S / state.opts.substeps,
        correlation_names=names,
        correlation=main.correlation(names) if names else np.zeros((0, 0)),
        residual_rms={t: c.sigma[t] for c in final for t in c.sigma},
        inflation={t: c.inflation[t] for c in final for t in c.inflation},
        simulations=state.counter.simulations,
        samples_simulated=state.counter.samples,
        elapsed_s=elapsed,
        template=state.template,
        battery=state.battery,
        substeps=state.opts.substeps,
        collinear=list(state.collinear),
    )
