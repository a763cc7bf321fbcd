"""One least-squares problem of the fit: free parameters, the test units they are fitted to, residuals and
their Jacobian, and the covariance of the estimate.

Residuals are (prediction - measurement) / sigma of the test's channel, so tests of different units (angle in
rad, torque in N m) weigh by their noise. The Jacobian is by forward differences, simulating again only the
units a parameter acts on (a release's initial angle moves only that release; the passive parameters do not
act on the isometric tests), which is where the fit spends its time.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from .data import BatteryData
from .predict import Unit, measured, nuisance_test, predict_unit, units_of

__all__ = ["Problem", "Covariance", "PASSIVE", "ACTIVE", "DYNAMIC", "FATIGUE", "SimulationCounter"]

PASSIVE: tuple[str, ...] = ("k1", "k2", "k3", "B1", "B2", "B3")
ACTIVE: tuple[str, ...] = ("Fmax", "theta_opt", "w", "Ta", "I_thr_mA", "I_sat_mA")
DYNAMIC: tuple[str, ...] = ("c1", "c2")
FATIGUE: tuple[str, ...] = ("mu_min", "T_fat", "T_rec")
_ISOMETRIC = ("recruitment", "force_angle", "activation")
#: Length of the blocks of consecutive samples treated as one cluster in the covariance [s].
CLUSTER_S = 2.0


@dataclass
class SimulationCounter:
    """How many unit simulations and samples the fit has run (for the benchmark and the report).

    Attributes
    ----------
    simulations : int
        Calls of :func:`~fesmpc.identification.predict.predict_unit`.
    samples : int
        Samples simulated in them.
    """

    simulations: int = 0
    samples: int = 0


def _acts_on(name: str, unit: Unit, free_leg: bool, stimulated: bool) -> bool:
    """Whether parameter ``name`` changes the prediction of ``unit``, from what the unit holds: the passive
    torques act only where the leg moves (a locked arm's load cell reads the muscle alone), the muscle's
    parameters only where it is stimulated, force-velocity only where both, fatigue only in the fatigue test."""
    if name.startswith(("theta0[", "omega0[")):
        return unit.key == f"pendulum[{name[name.index('[') + 1 : -1]}]"
    if name.startswith("tare["):
        return unit.test == nuisance_test(name)
    if name in PASSIVE:
        return free_leg
    if name in DYNAMIC:
        return free_leg and stimulated
    if name in FATIGUE:
        return unit.test == "fatigue" and stimulated
    return stimulated  # the muscle's strength, force-length, activation and recruitment


@dataclass(frozen=True)
class Covariance:
    """Covariance of the free parameters at a solution.

    Attributes
    ----------
    names : list of str
        Free parameters (nuisance initial states included).
    cov : ndarray
        Their covariance (SI units; mA for the currents).
    sigma : dict
        Per test, the RMS of its residuals in its channel's unit (rad or N m).
    inflation : dict
        Per test, the variance of its residuals' block sums over their sum of squares (1 for white
        residuals; larger where they are correlated within a block, which the covariance accounts for).
    """

    names: list[str]
    cov: np.ndarray
    sigma: dict[str, float]
    inflation: dict[str, float]

    @property
    def se(self) -> dict[str, float]:
        """Standard errors by name."""
        d = np.sqrt(np.clip(np.diag(self.cov), 0.0, None))
        return dict(zip(self.names, d))

    def correlation(self, names: list[str] | None = None) -> np.ndarray:
        """Correlation matrix of ``names`` (default: all)."""
        idx = [self.names.index(n) for n in (names or self.names)]
        c = self.cov[np.ix_(idx, idx)]
        d = np.sqrt(np.clip(np.diag(c), 1e-300, None))
        return c / np.outer(d, d)


@dataclass
class Problem:
    """Fit ``free`` parameters to ``tests`` of ``battery``, the others held at ``values``.

    Attributes
    ----------
    battery : BatteryData
        The data.
    values : dict
        Every parameter's current value (updated by :meth:`solve`); nuisance initial states
        ``theta0[i]`` / ``omega0[i]`` of pendulum release ``i`` included.
    free : list of str
        The parameters fitted.
    tests : tuple of str
        The tests whose residuals count.
    bounds : dict
        ``name -> (low, high)``.
    scale : dict
        ``name -> typical magnitude`` (the solver's variable scaling).
    sigma : dict
        ``test -> noise level`` of its channel (rad or N m) dividing its residuals.
    delay_s, substeps
        Electromechanical delay [s] and RK4 substeps of the model.
    counter : SimulationCounter
        Counts the simulations.
    sparse : bool
        Difference only the units a parameter acts on (False: every unit for every parameter, as a plain
        finite-difference Jacobian does; the same numbers, for comparison).
    """

    battery: BatteryData
    values: dict[str, float]
    free: list[str]
    tests: tuple[str, ...]
    bounds: dict[str, tuple[float, float]]
    scale: dict[str, float]
    sigma: dict[str, float]
    delay_s: float
    substeps: int
    counter: SimulationCounter
    sparse: bool = True
    _units: list[tuple[Unit, list[np.ndarray]]] = field(default_factory=list, init=False, repr=False)
    _cache: tuple[np.ndarray, list[np.ndarray]] | None = field(default=None, init=False, repr=False)
    _content: list[tuple[bool, bool]] = field(default_factory=list, init=False, repr=False)

    def __post_init__(self) -> None:
        self._units = [(u, measured(self.battery[t], u)) for t in self.tests for u in units_of(self.battery[t])]
        self._content = []
        for u, _ in self._units:
            phases = [self.battery[u.test].phases[i] for i in u.phases]
            self._content.append(
                (any(p.setup != "locked" for p in phases), any(bool(np.any(p.current_mA > 0)) for p in phases))
            )

    # ------------------------------------------------------------------ vector <-> values
    def x(self) -> np.ndarray:
        """The free parameters' current values as a vector."""
        return np.array([self.values[n] for n in self.free])

    def _with(self, x: np.ndarray) -> dict[str, float]:
        v = dict(self.values)
        v.update(zip(self.free, map(float, x)))
        return v

    def _unit_residual(self, values: dict[str, float], unit: Unit, meas: list[np.ndarray]) -> np.ndarray:
        data = self.battery[unit.test]
        initial = {i: (values[f"theta0[{i}]"], values[f"omega0[{i}]"]) for i in unit.phases if f"theta0[{i}]" in values}
        pred = predict_unit(values, data, unit, delay_s=self.delay_s, substeps=self.substeps, initial=initial)
        self.counter.simulations += 1
        self.counter.samples += sum(p.size for p in pred)
        r = np.concatenate([p - m for p, m in zip(pred, meas)]) / self.sigma[unit.test]
        return np.where(np.isfinite(r), r, 1e6)  # a diverging candidate is a large residual, not a crash

    def _blocks(self, x: np.ndarray) -> list[np.ndarray]:
        if self._cache is not None and np.array_equal(self._cache[0], x):
            return self._cache[1]
        v = self._with(x)
        blocks = [self._unit_residual(v, u, m) for u, m in self._units]
        self._cache = (x.copy(), blocks)
        return blocks

    def residual(self, x: np.ndarray) -> np.ndarray:
        """Weighted residuals of all units at ``x``."""
        return np.concatenate(self._blocks(x))

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """Forward-difference Jacobian of :meth:`residual`, simulating only the units each parameter acts on."""
        base = self._blocks(x)
        sizes = [b.size for b in base]
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        jac = np.zeros((offsets[-1], len(self.free)))
        for j, name in enumerate(self.free):
            lo, hi = self.bounds[name]
            h = 1e-7 * max(abs(x[j]), self.scale[name])
            if x[j] + h > hi:
                h = -h
            xj = x.copy()
            xj[j] += h
            v = self._with(xj)
            for k, (unit, meas) in enumerate(self._units):
                if not self.sparse or _acts_on(name, unit, *self._content[k]):
                    jac[offsets[k] : offsets[k + 1], j] = (self._unit_residual(v, unit, meas) - base[k]) / h
        return jac

    # ------------------------------------------------------------------ solving
    def solve(self, *, loss: str = "linear", f_scale: float = 3.0, max_nfev: int = 60) -> float:
        """Least squares from the current values (bounds, scaling, ``loss``); updates :attr:`values` and
        returns the final cost (half the sum of the loss of the weighted residuals)."""
        if not self.free:
            return 0.5 * float(np.sum(self.residual(np.zeros(0)) ** 2))
        lo = np.array([self.bounds[n][0] for n in self.free])
        hi = np.array([self.bounds[n][1] for n in self.free])
        x0 = np.clip(self.x(), lo, hi)
        res = least_squares(
            self.residual,
            x0,
            jac=self.jacobian,
            bounds=(lo, hi),
            x_scale=np.array([self.scale[n] for n in self.free]),
            loss=loss,
            f_scale=f_scale,
            method="trf",
            max_nfev=max_nfev,
            xtol=1e-10,
            ftol=1e-10,
            gtol=1e-10,
        )
        self.values.update(zip(self.free, map(float, res.x)))
        return float(res.cost)

    def at_bound(self, rtol: float = 1e-6) -> list[str]:
        """Free parameters sitting on one of their bounds."""
        out = []
        for n in self.free:
            lo, hi = self.bounds[n]
            tol = rtol * max(abs(lo), abs(hi), self.scale[n])
            if self.values[n] <= lo + tol or self.values[n] >= hi - tol:
                out.append(n)
        return out

    def covariance(self, exclude: tuple[str, ...] = ()) -> Covariance:
        """Covariance of the free parameters (less ``exclude``, held fixed) at the current values.

        A cluster-robust sandwich ``(J'J)^-1 M (J'J)^-1`` with the meat ``M`` summed over blocks of
        :data:`CLUSTER_S` seconds of consecutive samples: residuals that are correlated within such a block
        (encoder quantisation of a slow movement, a leg at rest on one count) are not counted as independent
        information, which the plain ``s^2 (J'J)^-1`` would do.
        """
        names = [n for n in self.free if n not in exclude]
        keep = [self.free.index(n) for n in names]
        x = self.x()
        jac = self.jacobian(x)[:, keep]
        blocks = self._blocks(x)
        meat = np.zeros((len(names), len(names)))
        sigma: dict[str, list[float]] = {}
        inflation: dict[str, list[float]] = {}
        row = 0
        n_clusters = 0
        for (unit, _), r in zip(self._units, blocks):
            n = max(1, int(round(CLUSTER_S / self.battery[unit.test].dt)))
            n_clusters += -(-r.size // n)
            g = jac[row : row + r.size] * r[:, None]
            row += r.size
            for a in range(0, r.size, n):
                s = g[a : a + n].sum(axis=0)
                meat += np.outer(s, s)
                inflation.setdefault(unit.test, [0.0, 0.0])[0] += float(r[a : a + n].sum() ** 2)
            inflation[unit.test][1] += float(r @ r)
            sigma.setdefault(unit.test, []).extend(r.tolist())
        bread = np.linalg.pinv(jac.T @ jac)
        n_obs, k = jac.shape
        clusters = max(2, n_clusters)
        # the usual small-sample correction of a cluster-robust covariance (few clusters understate it)
        cr1 = clusters / (clusters - 1) * (n_obs - 1) / max(1, n_obs - k)
        cov = cr1 * (bread @ meat @ bread)
        return Covariance(
            names,
            0.5 * (cov + cov.T),
            {t: float(np.sqrt(np.mean(np.square(v)))) * self.sigma[t] for t, v in sigma.items()},
            {t: v[0] / v[1] if v[1] > 0 else 1.0 for t, v in inflation.items()},
        )
