"""Participants: the parameter files (TOML), their validation, and the lookup of built-in and user files.

A participant file has the sections ``[model]`` (every parameter of ``docs/model.md``, SI units, with
``theta_opt_deg`` in degrees), ``[stimulation]`` (current range in mA), ``[weights]`` (Q, R of the NMPC),
and optionally ``[fatigue]``, ``[pid]``, ``[virtual]`` (the mismatch profile of the virtual participant) and
``[motor]`` (the knee motor of a hybrid machine, :mod:`fesmpc.model.motor`).
Unknown keys are errors. Built-in participants ship in ``fesmpc/model/data``; user participants are read
from ``$FESMPC_PARTICIPANTS`` (a folder, ``os.pathsep``-separated list allowed) or given as a path.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, overload

import numpy as np
from pydantic import Field, field_validator, model_validator
from pydantic_core import PydanticUndefined

from ..errors import InputError
from .motor import MotorParams, MotorSection
from .params import KneeParams
from .validation import StrictModel, plausible, read_toml, validated

__all__ = [
    "Participant",
    "Stimulation",
    "PIDGains",
    "VirtualProfile",
    "ParticipantFileError",
    "load_participant",
    "list_participants",
    "builtin_participants",
    "normalised_stimulation",
]


class ParticipantFileError(InputError):
    """A participant file is missing, unreadable or invalid. The message names the file and the field."""


# ----------------------------------------------------------------------------------- file schema


def _num(default: Any = PydanticUndefined) -> Any:
    """A finite number (NaN and infinities refused), with ``default`` if given."""
    return Field(default=default, allow_inf_nan=False)


# Physically plausible ranges (a human shank and foot on a leg-extension machine, the quadriceps, surface
# stimulation): wide enough for any person and for what `fesmpc identify` can fit (its bounds lie within),
# narrow enough that a typing error (1e308, a value in the wrong unit) is refused, naming the range.
_LEG = "a person's shank and foot"
_Q = "a person's quadriceps"
_I = "the currents surface stimulators deliver: RehaStim 2 up to 126 mA, P24 up to 150 mA"


class _ModelSection(StrictModel):
    J: Annotated[float, plausible(0.01, 2.0, "kg m^2", f"the inertia of {_LEG} about the knee")] = _num()
    m: Annotated[float, plausible(0.5, 20.0, "kg", f"the mass of {_LEG}")] = _num()
    l: Annotated[float, plausible(0.05, 0.6, "m", f"the knee to the centre of mass of {_LEG}")] = _num()
    k1: Annotated[float, plausible(0.0, 200.0, "N m", "the passive elastic moment's scale")] = _num()
    k2: Annotated[float, plausible(0.0, 20.0, "1/rad", "the passive elastic moment's rate", low_open=True)] = _num()
    k3: Annotated[float, plausible(-1.0, 3.0, "rad", "the passive elastic moment's neutral angle")] = _num()
    B1: Annotated[float, plausible(0.0, 20.0, "N m", "the passive viscous moment's saturating part")] = _num()
    B2: Annotated[float, plausible(0.0, 100.0, "s/rad", "the passive viscous moment's saturation rate")] = _num()
    B3: Annotated[float, plausible(0.0, 50.0, "N m s/rad", "the passive viscous moment's linear part")] = _num()
    Fmax: Annotated[float, plausible(0.0, 10000.0, "N", f"the largest force of {_Q}", low_open=True)] = _num()
    theta_opt_deg: float = Field(ge=0, le=180, allow_inf_nan=False)
    w: Annotated[float, plausible(0.0, 5.0, "rad", "the force-length curve's width", low_open=True)] = _num()
    Ta: Annotated[float, plausible(0.005, 2.0, "s", f"the activation time constant of {_Q}")] = _num()
    r0: Annotated[float, plausible(0.0, 0.15, "m", f"the moment arm of {_Q} at full extension")] = _num()
    r1: Annotated[float, plausible(-0.1, 0.1, "m/rad", "the moment arm's slope")] = _num()
    r2: Annotated[float, plausible(-0.1, 0.1, "m/rad^2", "the moment arm's curvature")] = _num()
    c1: float = Field(ge=0, lt=1, allow_inf_nan=False)
    c2: Annotated[float, plausible(0.0, 50.0, "s/rad", "the force-velocity curve's rate")] = _num()
    g: Annotated[float, plausible(9.7, 9.9, "m/s^2", "gravity at the Earth's surface")] = _num(9.81)
    L_load: Annotated[float, plausible(0.0, 1.0, "m", "a weight on the machine's arm", low_open=True)] = _num(0.35)


class _StimulationSection(StrictModel):
    I_thr_mA: Annotated[float, plausible(0.0, 150.0, "mA", _I, low_open=True)] = _num()
    I_sat_mA: Annotated[float, plausible(0.0, 150.0, "mA", _I, low_open=True)] = _num()
    I_max_mA: Annotated[float, plausible(0.0, 150.0, "mA", _I, low_open=True)] | None = _num(None)
    frequency_Hz: Annotated[float, plausible(0.0, 200.0, "Hz", "stimulation frequencies of FES", low_open=True)] = _num(
        35.0
    )
    pulse_width_us: Annotated[
        float, plausible(0.0, 1000.0, "us", "pulse widths of FES on surface electrodes", low_open=True)
    ] = _num(400.0)

    @model_validator(mode="after")
    def _order(self) -> _StimulationSection:
        if self.I_sat_mA <= self.I_thr_mA:
            raise InputError(
                f"I_sat_mA must be greater than I_thr_mA (got I_thr_mA={self.I_thr_mA}, I_sat_mA={self.I_sat_mA})"
            )
        if self.I_max_mA is not None and not self.I_thr_mA < self.I_max_mA <= self.I_sat_mA:
            raise InputError(f"I_max_mA must be in (I_thr_mA, I_sat_mA] = ({self.I_thr_mA}, {self.I_sat_mA}]")
        return self


class _WeightsSection(StrictModel):
    Q: list[float] | list[list[float]] = Field(default_factory=lambda: [10.0, 5.0, 1.0])
    R: Annotated[float, plausible(0.0, 1e6, "", "the input weight", low_open=True)] = _num(1.0)

    @field_validator("Q")
    @classmethod
    def _q_psd(cls, v: Any) -> Any:
        q = np.asarray(v, dtype=float)
        if q.shape == (3,):
            q = np.diag(q)
        if q.shape != (3, 3):
            raise InputError(f"Q must be 3 diagonal entries or a 3x3 matrix (got shape {q.shape})")
        if not np.all(np.isfinite(q)):
            raise InputError("Q must be finite")
        if not np.allclose(q, q.T, rtol=0, atol=1e-12):
            raise InputError("Q must be symmetric")
        lam = np.linalg.eigvalsh(q)
        if lam.min() < -1e-12 * max(1.0, abs(lam).max()):
            raise InputError(f"Q must be positive semidefinite (smallest eigenvalue {lam.min():.4g})")
        return v


class _FatigueSection(StrictModel):
    mu_min: float = Field(default=0.2, gt=0, le=1, allow_inf_nan=False)
    T_fat_s: Annotated[float, plausible(0.0, 3600.0, "s", "a muscle's time to tire", low_open=True)] = _num(90.0)
    T_rec_s: Annotated[float, plausible(0.0, 3600.0, "s", "a muscle's time to recover", low_open=True)] = _num(50.0)


class _PIDSection(StrictModel):
    kp: Annotated[float, plausible(0.0, 1000.0, "1/rad", "a PID gain on the angle in rad")] = _num(2.0)
    ki: Annotated[float, plausible(0.0, 1000.0, "1/(rad s)", "a PID gain")] = _num(4.0)
    kd: Annotated[float, plausible(0.0, 1000.0, "s/rad", "a PID gain")] = _num(0.15)


class _VirtualSection(StrictModel):
    param_scale: dict[str, float] = Field(default_factory=dict)
    param_spread: float = Field(default=0.10, ge=0, lt=0.5, allow_inf_nan=False)
    static_spread: float = Field(default=0.03, ge=0, lt=0.5, allow_inf_nan=False)
    delay_s: float = Field(default=0.03, ge=0, le=0.2, allow_inf_nan=False)
    encoder_counts: int = Field(default=4000, ge=16)
    noise_deg: Annotated[float, plausible(0.0, 10.0, "deg", "an angle sensor's noise")] = _num(0.0)
    tremor_deg: Annotated[float, plausible(0.0, 10.0, "deg", "a tremor's amplitude")] = _num(0.0)
    tremor_Hz: Annotated[float, plausible(0.0, 30.0, "Hz", "a tremor's frequency", low_open=True)] = _num(6.0)
    fatigue: bool = True

    @field_validator("param_scale")
    @classmethod
    def _known(cls, v: dict[str, float]) -> dict[str, float]:
        allowed = set(_ModelSection.model_fields) - {"theta_opt_deg"} | {"theta_opt"}
        for k, s in v.items():
            if k not in allowed:
                raise InputError(f"unknown model parameter {k!r} (allowed: {', '.join(sorted(allowed))})")
            if not (math.isfinite(s) and 0.5 <= s <= 2.0):
                raise InputError(f"scale of {k!r} must be in [0.5, 2.0] (got {s})")
        return v


class _ParticipantFile(StrictModel):
    name: str = Field(min_length=1)
    description: str = ""
    model: _ModelSection
    stimulation: _StimulationSection
    weights: _WeightsSection = Field(default_factory=_WeightsSection)
    fatigue: _FatigueSection = Field(default_factory=_FatigueSection)
    pid: _PIDSection = Field(default_factory=_PIDSection)
    virtual: _VirtualSection = Field(default_factory=_VirtualSection)
    motor: MotorSection = Field(default_factory=MotorSection)
    identification: dict[str, Any] | None = None


# ----------------------------------------------------------------------------------- public objects
def normalised_stimulation(current_mA: np.ndarray | float, I_thr_mA: float, I_sat_mA: float) -> np.ndarray:
    """Normalised stimulation a muscle with threshold ``I_thr_mA`` and saturation ``I_sat_mA`` receives from
    ``current_mA``: 0 up to the threshold, 1 from saturation, linear between [-].

    Parameters
    ----------
    current_mA : array-like or float
        Stimulation current [mA].
    I_thr_mA, I_sat_mA : float
        Motor threshold and saturation current [mA], ``I_sat_mA > I_thr_mA``.
    """
    c = np.asarray(current_mA, dtype=float)
    return np.clip((c - I_thr_mA) / (I_sat_mA - I_thr_mA), 0.0, 1.0)


@dataclass(frozen=True)
class Stimulation:
    """Stimulator settings of a participant.

    Attributes
    ----------
    I_thr_mA, I_sat_mA : float
        Current at motor threshold and at saturation [mA]; ``I = I_thr + u (I_sat - I_thr)`` for ``u > 0``.
    I_max_mA : float
        Hard current limit for this participant [mA] (``<= I_sat_mA``).
    frequency_Hz : float
        Pulse frequency [Hz].
    pulse_width_us : float
        Pulse width [us].
    """

    I_thr_mA: float
    I_sat_mA: float
    I_max_mA: float
    frequency_Hz: float = 35.0
    pulse_width_us: float = 400.0

    @property
    def u_max(self) -> float:
        """Largest normalised stimulation the current limit allows [-]."""
        return (self.I_max_mA - self.I_thr_mA) / (self.I_sat_mA - self.I_thr_mA)

    @overload
    def current_mA(self, u: float) -> float: ...

    @overload
    def current_mA(self, u: np.ndarray) -> np.ndarray: ...

    def current_mA(self, u: np.ndarray | float) -> np.ndarray | float:
        """Current [mA] for normalised stimulation ``u`` (0 for ``u <= 0``): a float for a float (the session
        loop's one conversion, every sample, without NumPy's cost on a scalar), an array for an array.

        Parameters
        ----------
        u : float or ndarray
            Normalised stimulation [-].
        """
        if isinstance(u, float | int):
            return self.I_thr_mA + u * (self.I_sat_mA - self.I_thr_mA) if u > 0.0 else 0.0
        a = np.asarray(u, dtype=float)
        return np.where(a > 0.0, self.I_thr_mA + a * (self.I_sat_mA - self.I_thr_mA), 0.0)

    def u_for_current(self, current_mA: float) -> float:
        """Normalised stimulation this participant's muscle receives from ``current_mA`` [mA]: 0 up to the
        threshold, 1 from saturation (the inverse of :meth:`current_mA` within them) [-].

        Parameters
        ----------
        current_mA : float
            Stimulation current [mA].
        """
        return float(normalised_stimulation(current_mA, self.I_thr_mA, self.I_sat_mA))


@dataclass(frozen=True)
class PIDGains:
    """PID gains on the angle error ``theta - theta_ref`` [rad] giving normalised stimulation.

    Attributes
    ----------
    kp : float
        Proportional gain [1/rad].
    ki : float
        Integral gain [1/(rad s)].
    kd : float
        Derivative gain [s/rad].
    """

    kp: float
    ki: float
    kd: float


@dataclass(frozen=True)
class VirtualProfile:
    """How the virtual participant's leg differs from the controller's model.

    Attributes
    ----------
    param_scale : dict
        Fixed multiplicative errors per model parameter (applied before the random spread).
    param_spread : float
        Relative standard deviation of the seeded random errors of the dynamic parameters [-].
    static_spread : float
        Relative standard deviation of the errors of the static torque balance (mass, lever, strength) [-].
    delay_s : float
        Electromechanical delay [s].
    encoder_counts : int
        Encoder resolution [counts/rev].
    noise_deg : float
        Standard deviation of white measurement noise [deg].
    tremor_deg, tremor_Hz : float
        Amplitude [deg] and frequency [Hz] of a sinusoidal tremor added to the angle.
    fatigue : bool
        Whether the virtual leg fatigues slowly during every protocol.
    """

    param_scale: dict[str, float] = field(default_factory=dict)
    param_spread: float = 0.10
    static_spread: float = 0.03
    delay_s: float = 0.03
    encoder_counts: int = 4000
    noise_deg: float = 0.0
    tremor_deg: float = 0.0
    tremor_Hz: float = 6.0
    fatigue: bool = True


@dataclass(frozen=True)
class Participant:
    """One participant: model parameters, stimulator settings, NMPC weights, PID gains, mismatch profile.

    Usually read from a participant file (:func:`load_participant`); the fields are its attributes.

    Parameters
    ----------
    name : str
        Identifier (``P1``).
    params : KneeParams
        Parameters of the knee model (SI units).
    stimulation : Stimulation
        Stimulator settings and the hard current limit.
    Q : ndarray, shape (3, 3)
        NMPC state weight (on ``[theta, omega, a]`` in rad, rad/s, -).
    R : float
        NMPC input weight.
    pid : PIDGains
        Gains of the comparison PID.
    virtual : VirtualProfile
        Mismatch profile of the virtual participant.
    description : str
        Free text.
    source : str
        ``built-in`` or the file it was read from.
    identification : dict or None
        The ``[identification]`` table of a file ``fesmpc identify`` wrote (data, standard errors, statuses).
    has_fatigue_table : bool
        Whether the file gave a ``[fatigue]`` table; without one the fatigue parameters in ``params``
        (``mu_min``, ``T_fat``, ``T_rec``) are defaults, not this person's (a fatigue-aware controller refuses
        them).
    motor : MotorParams
        The knee motor of a hybrid machine (the ``[motor]`` table, or the documented defaults).
    """

    name: str
    params: KneeParams
    stimulation: Stimulation
    Q: np.ndarray
    R: float
    pid: PIDGains
    virtual: VirtualProfile
    description: str = ""
    source: str = "built-in"
    identification: dict[str, Any] | None = None
    has_fatigue_table: bool = True
    motor: MotorParams = field(default_factory=MotorParams)

    def current_mA(self, u: np.ndarray | float) -> np.ndarray | float:
        """Stimulation current [mA] for normalised stimulation ``u`` (``stimulation.current_mA(u)``).

        Parameters
        ----------
        u : float or ndarray
            Normalised stimulation [-].
        """
        return self.stimulation.current_mA(u)


def participant_from_dict(data: dict[str, Any], source: str = "<dict>") -> Participant:
    """Validate a parsed participant file and build the :class:`Participant`."""
    f = validated(_ParticipantFile, data, "participant", source, ParticipantFileError)
    m = f.model
    model_kw = m.model_dump(exclude={"theta_opt_deg"})
    params = KneeParams(
        **model_kw,
        theta_opt=math.radians(m.theta_opt_deg),
        mu_min=f.fatigue.mu_min,
        T_fat=f.fatigue.T_fat_s,
        T_rec=f.fatigue.T_rec_s,
    )
    s = f.stimulation
    stim = Stimulation(
        I_thr_mA=s.I_thr_mA,
        I_sat_mA=s.I_sat_mA,
        I_max_mA=s.I_sat_mA if s.I_max_mA is None else s.I_max_mA,
        frequency_Hz=s.frequency_Hz,
        pulse_width_us=s.pulse_width_us,
    )
    Q = np.asarray(f.weights.Q, dtype=float)
    if Q.ndim == 1:
        Q = np.diag(Q)
    Q.setflags(write=False)
    v = f.virtual
    return Participant(
        name=f.name,
        params=params,
        stimulation=stim,
        Q=Q,
        R=float(f.weights.R),
        pid=PIDGains(**f.pid.model_dump()),
        virtual=VirtualProfile(**v.model_dump()),
        description=f.description,
        source=source,
        identification=f.identification,
        has_fatigue_table="fatigue" in data,
        motor=f.motor.params(),
    )


def _read(path: Path) -> Participant:
    return participant_from_dict(read_toml(path, "participant", ParticipantFileError), str(path))


def builtin_participants() -> list[str]:
    """Names of the participants shipped with the package."""
    data = resources.files("fesmpc.model") / "data"
    return sorted(p.name[:-5] for p in data.iterdir() if p.name.endswith(".toml"))


def _user_dirs() -> list[Path]:
    env = os.environ.get("FESMPC_PARTICIPANTS", "")
    return [Path(d) for d in env.split(os.pathsep) if d]


def list_participants(extra_dirs: list[Path] | None = None) -> list[Participant]:
    """All participants: built-in ones, then those in ``$FESMPC_PARTICIPANTS`` and ``extra_dirs``.

    Parameters
    ----------
    extra_dirs : list of Path, optional
        More places to read participants from, after ``$FESMPC_PARTICIPANTS``: a folder (every ``*.toml`` file
        in it, in name order) or a participant file. One that does not exist raises ``ParticipantFileError``.
    """
    out = [load_participant(n) for n in builtin_participants()]
    for d in _user_dirs() + list(extra_dirs or []):
        if d.is_file():
            out.append(_read(d))
        elif d.is_dir():
            out += [_read(p) for p in sorted(d.glob("*.toml"))]
        else:
            raise ParticipantFileError(f"participant folder {d} does not exist")
    return out


def load_participant(name_or_path: str | os.PathLike[str]) -> Participant:
    """Load a participant.

    Parameters
    ----------
    name_or_path : str or path
        A built-in name (``"P1"``), the name of a file in ``$FESMPC_PARTICIPANTS``, or a path to a file.
    """
    text = str(name_or_path)
    path = Path(text)
    if path.suffix == ".toml" or os.sep in text or path.is_file():
        if not path.is_file():
            raise ParticipantFileError(f"participant file {path} does not exist")
        return _read(path)
    if text in builtin_participants():
        ref = resources.files("fesmpc.model") / "data" / f"{text}.toml"
        with resources.as_file(ref) as p:
            participant = _read(Path(p))
        return participant.__class__(**{**participant.__dict__, "source": "built-in"})
    for d in _user_dirs():
        candidate = d / f"{text}.toml"
        if candidate.is_file():
            return _read(candidate)
    known = builtin_participants() + sorted(p.stem for d in _user_dirs() if d.is_dir() for p in d.glob("*.toml"))
    raise ParticipantFileError(
        f"unknown participant {text!r}: give a built-in name ({', '.join(known)}) or a path to a .toml file"
    )
