"""The model's prediction of an identification test, simulated with the simulated leg's own kernels.

A test is split into *units* that the fit can simulate on their own: each release of the pendulum test (the
leg starts from its own fitted initial angle and velocity), and each other test as a whole (its phases in
order, activation and fitness carried from one to the next). :func:`predict_unit` returns the prediction of
the measured channel of every phase: the angle where the leg is free, the load-cell torque where it is locked.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from ..model import KneeParams
from ..model.participants import normalised_stimulation
from ..plant import PlantConfig, SimulatedLeg
from .data import PhaseData, TestData

__all__ = [
    "Unit",
    "units_of",
    "predict_unit",
    "MODEL_FIELDS",
    "release_start",
    "release_window",
    "torque_baseline",
    "tare_name",
    "nuisance_test",
    "measured",
]

#: The :class:`~fesmpc.model.KneeParams` fields (the rest of a parameter dict is the stimulation's).
MODEL_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(KneeParams))
#: How far the measured angle must move before a release counts as started [rad] (0.3 deg).
RELEASE_THRESHOLD = 0.3 * np.pi / 180
#: A released leg has settled once it stays this close to its final angle [rad] (0.2 deg) ...
SETTLED = 0.2 * np.pi / 180
#: ... and the fit keeps this long after that [s].
SETTLED_TAIL_S = 0.3


def release_start(theta: np.ndarray) -> int:
    """Index from which a release phase is fitted: a few samples before the angle first leaves its held value.

    Parameters
    ----------
    theta : ndarray
        Measured angle of the phase [rad].
    """
    moved = np.flatnonzero(np.abs(theta - theta[0]) > RELEASE_THRESHOLD)
    return 0 if moved.size == 0 else max(0, int(moved[0]) - 3)


def release_window(theta: np.ndarray, dt: float) -> tuple[int, int]:
    """Samples ``[start, stop)`` of a release that the fit uses: from just before the leg moves until it has
    settled (stays within :data:`SETTLED` of its final angle), plus :data:`SETTLED_TAIL_S`. A leg at rest
    on one encoder count for seconds gives the same quantisation error at every sample: no information,
    but a bias if fitted.

    Parameters
    ----------
    theta : ndarray
        Measured angle of the phase [rad].
    dt : float
        Sampling period [s].
    """
    start = release_start(theta)
    final = float(np.mean(theta[-max(1, int(0.5 / dt)) :]))
    away = np.flatnonzero(np.abs(theta - final) > SETTLED)
    stop = theta.size if away.size == 0 else min(theta.size, int(away[-1]) + 1 + int(SETTLED_TAIL_S / dt))
    return start, max(stop, start + 2)


def tare_name(test: str, phase: int) -> str:
    """Name of the nuisance parameter of a locked phase's load-cell offset (its reading at rest) [N m].

    Parameters
    ----------
    test : str
        The test.
    phase : int
        Index of the locked phase in the test.
    """
    return f"tare[{test}:{phase}]"


def nuisance_test(name: str) -> str | None:
    """The test a nuisance parameter belongs to (a release's ``theta0[i]`` / ``omega0[i]``: the pendulum; a
    ``tare[test:i]``: its test), or None for a parameter of the model.

    Parameters
    ----------
    name : str
        A parameter name of the fit.
    """
    if name.startswith(("theta0[", "omega0[")):
        return "pendulum"
    if name.startswith("tare["):
        return name[5 : name.index(":")]
    return None


def torque_baseline(phase: PhaseData, dt: float) -> float:
    """Load-cell reading of the relaxed muscle in a locked phase [N m]: the median over the rest before the
    first stimulation (a tared cell reads about 0; an untared one, the passive and gravity torques).

    Parameters
    ----------
    phase : PhaseData
        A locked phase.
    dt : float
        Sampling period [s].
    """
    on = np.flatnonzero(phase.current_mA > 0)
    n_rest = phase.current_mA.size if on.size == 0 else int(on[0])
    n_rest = int(0.8 * n_rest)
    return float(np.median(phase.torque[:n_rest])) if n_rest >= 5 else 0.0


@dataclass(frozen=True)
class Unit:
    """A part of a test the fit simulates on its own.

    Attributes
    ----------
    test : str
        The test it belongs to.
    phases : tuple of int
        Indices of its phases in the test.
    key : str
        Unique name (``pendulum[2]``, ``recruitment``).
    """

    test: str
    phases: tuple[int, ...]
    key: str


def units_of(data: TestData) -> list[Unit]:
    """The units of a test: one per release for the pendulum, the whole test otherwise.

    Parameters
    ----------
    data : TestData
        The test.
    """
    if data.test == "pendulum":
        return [Unit(data.test, (i,), f"pendulum[{i}]") for i, p in enumerate(data.phases) if p.setup == "release"]
    return [Unit(data.test, tuple(range(len(data.phases))), data.test)]


def measured(data: TestData, unit: Unit) -> list[np.ndarray]:
    """The measured channel of each phase of ``unit``, as :func:`predict_unit` predicts it (the torque of a
    locked phase, the angle of a free one; a release from its start until it has settled).

    Parameters
    ----------
    data : TestData
        The test.
    unit : Unit
        Which part.
    """
    out = []
    for i in unit.phases:
        p = data.phases[i]
        if p.setup == "locked":
            out.append(p.torque)
        elif p.setup == "release":
            a, b = release_window(p.theta, data.dt)
            out.append(p.theta[a:b])
        else:
            out.append(p.theta)
    return out


def predict_unit(
    values: dict[str, float],
    data: TestData,
    unit: Unit,
    *,
    delay_s: float,
    substeps: int,
    initial: dict[int, tuple[float, float]] | None = None,
) -> list[np.ndarray]:
    """Simulate ``unit`` of a test with the parameters ``values``.

    Parameters
    ----------
    values : dict
        Every :class:`~fesmpc.model.KneeParams` field and ``I_thr_mA``, ``I_sat_mA`` (SI units, mA).
    data : TestData
        The test (its currents drive the model; its lock angles are the measured ones).
    unit : Unit
        Which part.
    delay_s : float
        Electromechanical delay [s].
    substeps : int
        RK4 substeps per sample.
    initial : dict, optional
        For release phases: ``{phase index: (theta0 [rad], omega0 [rad/s])}`` at the fitted start (default:
        the measured angle, at rest).

    Returns
    -------
    list of ndarray
        Per phase: the predicted load-cell torque, the muscle's plus the phase's offset ``tare[test:i]`` in
        ``values`` (locked), or the angle (free; a release from its start until it has settled).
    """
    params = KneeParams(**{k: values[k] for k in MODEL_FIELDS})
    fatigue = data.test == "fatigue"
    config = PlantConfig(substeps=substeps, delay_s=delay_s, fatigue=fatigue)
    first = data.phases[unit.phases[0]]
    leg = SimulatedLeg(params, data.dt, config, x0=[float(first.theta[0]), 0.0, 0.0, 1.0])
    out = []
    for i in unit.phases:
        p = data.phases[i]
        u = normalised_stimulation(p.current_mA, values["I_thr_mA"], values["I_sat_mA"])
        if p.setup == "locked":
            leg.lock(float(np.median(p.theta)))
            out.append(leg.simulate(u)[1] + values.get(tare_name(data.test, i), 0.0))
        elif p.setup == "release":
            s0, s1 = release_window(p.theta, data.dt)
            leg.lock(float(p.theta[0]))
            leg.simulate(u[:s0])
            th0, om0 = (initial or {}).get(i, (float(p.theta[s0]), 0.0))
            leg.unlock(to_rest=False)
            leg.x[0], leg.x[1] = th0, om0
            out.append(leg.simulate(u[s0:s1])[0])
            if i != unit.phases[-1]:  # the rest of the phase only carries the state into the next one
                leg.simulate(u[s1:])
        else:
            if leg.locked_angle is not None:
                leg.unlock(to_rest=False)
                leg.x[0], leg.x[1] = float(p.theta[0]), 0.0
            out.append(leg.simulate(u)[0])
    return out
