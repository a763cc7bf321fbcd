"""The fitted participant: each parameter's estimate, standard error and status, the fit's residuals, and the
participant file (with its ``[identification]`` table) written from them.

Statuses: ``measured`` (determined by the data, with a standard error), ``conditional`` (determined given a
collinear partner that was fixed), ``undetermined`` (fitted, but the data do not determine it and there is no
stated value to fix it at: its value is a guess, its standard error large), ``fixed`` (not identifiable from
the data: held at the template's value, with the reason), ``bound`` (ended on a bound, e.g. saturation never
reached), ``input`` (mass, centre of mass, inertia: given, not fitted) and ``template`` (no test for it in the battery).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..model import KneeModel, KneeParams, Participant
from ..model.participants import participant_from_dict
from .predict import MODEL_FIELDS, Unit, measured, predict_unit, units_of

if TYPE_CHECKING:  # pragma: no cover
    from .data import BatteryData

__all__ = ["ParameterEstimate", "IdentificationResult"]

#: Units of the identified parameters, for tables and the file.
UNITS: dict[str, str] = {
    "J": "kg m^2",
    "m": "kg",
    "l": "m",
    "k1": "N m",
    "k2": "1/rad",
    "k3": "rad",
    "B1": "N m",
    "B2": "s/rad",
    "B3": "N m s/rad",
    "Fmax": "N",
    "theta_opt": "rad",
    "w": "rad",
    "Ta": "s",
    "I_thr_mA": "mA",
    "I_sat_mA": "mA",
    "c1": "-",
    "c2": "s/rad",
    "mu_min": "-",
    "T_fat": "s",
    "T_rec": "s",
    "r0": "m",
    "r1": "m/rad",
    "r2": "m/rad^2",
}


@dataclass(frozen=True)
class ParameterEstimate:
    """One parameter of the fitted participant.

    Attributes
    ----------
    name : str
        Parameter name (as in :class:`~fesmpc.model.KneeParams`; ``I_thr_mA``, ``I_sat_mA`` for the currents).
    value : float
        Estimate (SI units; mA for the currents; rad for ``theta_opt``).
    se : float or None
        Standard error (None where not estimated from the data).
    status : str
        ``measured``, ``conditional``, ``undetermined``, ``fixed``, ``bound``, ``input`` or ``template``.
    note : str
        Why (for every status other than ``measured``).
    """

    name: str
    value: float
    se: float | None
    status: str
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        """TOML/JSON-ready (no None: a missing standard error is left out)."""
        d: dict[str, Any] = {"value": self.value, "status": self.status, "unit": UNITS.get(self.name, "")}
        if self.se is not None and math.isfinite(self.se):
            d["se"] = self.se
        if self.note:
            d["note"] = self.note
        return d


@dataclass(frozen=True)
class IdentificationResult:
    """What :func:`~fesmpc.identification.fit.identify` found.

    Attributes
    ----------
    name : str
        Name of the fitted participant.
    estimates : dict of str to ParameterEstimate
        Every identified (or input, or fixed) parameter.
    values : dict
        All parameter values the model was simulated with (nuisance initial states included).
    delay_s, delay_resolution_s : float
        Electromechanical delay and the resolution of its grid search [s].
    correlation_names : list of str
        Parameters of :attr:`correlation`.
    correlation : ndarray
        Correlation matrix of the final fit's free parameters.
    residual_rms : dict
        Per test, the RMS of the residuals (rad for angle tests, N m for torque tests).
    inflation : dict
        Per test, the variance inflation for autocorrelated residuals used in the standard errors.
    simulations, samples_simulated : int
        Model simulations the fit ran, and their samples.
    elapsed_s : float
        Wall time of the fit [s].
    template : Participant
        Where fixed values, weights, PID gains and the mismatch profile came from.
    battery : BatteryData
        The data.
    substeps : int
        RK4 substeps of the model per sample.
    collinear : list of (str, str, str, float)
        Nearly collinear pairs found in each stage's fit with all its parameters free: ``(data, a, b,
        correlation)`` (``data``: the tests, or ``joint``).
    """

    name: str
    estimates: dict[str, ParameterEstimate]
    values: dict[str, float]
    delay_s: float
    delay_resolution_s: float
    correlation_names: list[str]
    correlation: np.ndarray
    residual_rms: dict[str, float]
    inflation: dict[str, float]
    simulations: int
    samples_simulated: int
    elapsed_s: float
    template: Participant
    battery: BatteryData = field(repr=False)
    substeps: int = 5
    collinear: list[tuple[str, str, str, float]] = field(default_factory=list)

    @property
    def params(self) -> KneeParams:
        """The fitted model parameters."""
        return KneeParams(**{k: self.values[k] for k in MODEL_FIELDS})

    def collinear_pairs(self, threshold: float = 0.9) -> list[tuple[str, str, float]]:
        """Pairs of the final fit's parameters correlated beyond ``threshold`` (absolute), strongest first.

        Parameters
        ----------
        threshold : float
            Absolute correlation.
        """
        names, c = self.correlation_names, self.correlation
        out = [
            (a, b, float(c[i, j]))
            for i, a in enumerate(names)
            for j, b in enumerate(names)
            if j > i and abs(c[i, j]) >= threshold
        ]
        return sorted(out, key=lambda p: -abs(p[2]))

    def to_file_dict(self) -> dict[str, Any]:
        """The participant file's content (TOML-ready)."""
        v, t = self.values, self.template
        data_stim = self.battery.metadata.get("stimulation", {})
        limit = float(data_stim.get("I_max_mA", v["I_sat_mA"]))
        model = {k: v[k] for k in ("J", "m", "l", "k1", "k2", "k3", "B1", "B2", "B3", "Fmax")}
        model["theta_opt_deg"] = math.degrees(v["theta_opt"])
        model.update({k: v[k] for k in ("w", "Ta", "r0", "r1", "r2", "c1", "c2", "g", "L_load")})
        stim = {
            "I_thr_mA": v["I_thr_mA"],
            "I_sat_mA": v["I_sat_mA"],
            "I_max_mA": min(limit, v["I_sat_mA"]),
            "frequency_Hz": float(data_stim.get("frequency_Hz", t.stimulation.frequency_Hz)),
            "pulse_width_us": float(data_stim.get("pulse_width_us", t.stimulation.pulse_width_us)),
        }
        virtual = {**asdict(t.virtual), "delay_s": self.delay_s}  # the template's profile, the measured delay
        meta = self.battery.metadata
        ident = {
            "data": str(self.battery.folder),
            "tests": {name: str(td.source) for name, td in self.battery.tests.items()},
            "plant": str(meta.get("plant", "")),
            "data_participant": str(meta.get("participant", "")),
            "template": t.name,
            "segment_source": self.estimates["m"].note,
            "electromechanical_delay_s": self.delay_s,
            "delay_resolution_s": self.delay_resolution_s,
            "parameters": {n: e.to_dict() for n, e in self.estimates.items()},
            "rms_residual": {
                k: (math.degrees(x) if k in ("pendulum", "dynamic") else x) for k, x in self.residual_rms.items()
            },
            "rms_residual_units": {k: ("deg" if k in ("pendulum", "dynamic") else "N m") for k in self.residual_rms},
            "not_identifiable": [
                n for n, e in self.estimates.items() if e.status in ("fixed", "conditional", "undetermined")
            ],
            "collinear": [{"data": d, "a": a, "b": b, "correlation": r} for d, a, b, r in self.collinear],
            "simulations": self.simulations,
        }
        return {
            "name": self.name,
            "description": f"identified from {self.battery.folder} by fesmpc identify (template {t.name})",
            "model": model,
            "stimulation": stim,
            "weights": {"Q": _q_entry(t.Q), "R": float(t.R)},
            "fatigue": {"mu_min": v["mu_min"], "T_fat_s": v["T_fat"], "T_rec_s": v["T_rec"]},
            "pid": asdict(t.pid),
            "virtual": virtual,
            "motor": asdict(t.motor),  # the machine's motor, not the person's: the template's, as it was
            "identification": ident,
        }

    def participant(self) -> Participant:
        """The fitted participant (validated as a file would be)."""
        return participant_from_dict(self.to_file_dict(), source=f"identified:{self.name}")

    def write(self, path: str | Path) -> Path:
        """Write the participant file to ``path`` (validated first; read back with ``load_participant``).

        Parameters
        ----------
        path : str or Path
            A ``.toml`` file.
        """
        import tomli_w

        self.participant()  # refuse to write a file that would not load
        p = Path(path)
        p.write_text(
            "# Written by fesmpc identify; see [identification] for the data, errors and statuses.\n"
            + tomli_w.dumps(self.to_file_dict())
        )
        return p

    def predictions(self) -> dict[str, list[tuple[Unit, list[np.ndarray], list[np.ndarray]]]]:
        """Per test, per unit: the measured channel and the fitted model's prediction of each phase."""
        out: dict[str, list] = {}
        for test, td in self.battery.tests.items():
            for unit in units_of(td):
                initial = {
                    i: (self.values[f"theta0[{i}]"], self.values[f"omega0[{i}]"])
                    for i in unit.phases
                    if f"theta0[{i}]" in self.values
                }
                pred = predict_unit(
                    self.values, td, unit, delay_s=self.delay_s, substeps=self.substeps, initial=initial
                )
                out.setdefault(test, []).append((unit, measured(td, unit), pred))
        return out

    def holding(self, angles_deg: tuple[float, ...] = (20.0, 40.0, 60.0)) -> dict[float, dict[str, float]]:
        """The static torque balance the controller relies on, per angle: the torque the muscle must give to
        hold it [N m] (gravity and passive elasticity), the equilibrium activation and the current [mA].

        Parameters
        ----------
        angles_deg : tuple of float
            Angles [deg].
        """
        return static_balance(self.participant(), angles_deg)


def _q_entry(q: np.ndarray) -> list:
    """Q as a participant file writes it: its diagonal where it is diagonal, else the full matrix."""
    if np.array_equal(q, np.diag(np.diag(q))):
        return [float(x) for x in np.diag(q)]
    return [[float(x) for x in row] for row in q]


def static_balance(
    participant: Participant, angles_deg: tuple[float, ...] = (20.0, 40.0, 60.0)
) -> dict[float, dict[str, float]]:
    """Per angle: holding torque [N m], equilibrium activation [-] and holding current [mA] of a participant.

    Parameters
    ----------
    participant : Participant
        Whose model.
    angles_deg : tuple of float
        Angles [deg].
    """
    model = KneeModel(participant.params)
    out = {}
    for a in angles_deg:
        th = math.radians(a)
        a_eq = model.equilibrium(th)[0]
        # at rest the muscle's torque balances gravity and the passive moments: the model's own kernel says it
        hold = model.muscle_torque(th, 0.0, a_eq)
        out[a] = {"torque_Nm": hold, "a_eq": a_eq, "current_mA": float(participant.stimulation.current_mA(a_eq))}
    return out
