"""Protocols as data: reference schedule, disturbances, load, fatigue, metric windows, isometric tests.

A protocol is a TOML file (the chapter's four ship as built-ins in ``fesmpc/experiments/data``)::

    name = "steps"
    duration_s = 35.0
    reference = [[5.0, 40.0], [15.0, 20.0], [25.0, 60.0]]   # [start_s, angle_deg]; no regulation before
    [windows]
    transient = [[5, 10], [15, 20], [25, 30]]                # [start_s, end_s]
    steady = [[10, 15], [20, 25], [30, 35]]

Optional: ``description``, ``load_lb`` (weight on the arm; the controller's model is told), ``fatigue``
(fatigue state on in the plant), ``terminal_angle_deg`` (the NMPC's CARE weight; default 40),
``[[disturbance]]`` tables (``t_s``, ``duration_s``, ``peak_Nm``), ``windows.current`` (RMS-current window),
and ``[isometric]`` (``angle_deg``, ``stimulation`` (normalised), ``pre_s``, ``post_s``) for the fatigue
sequence. Unknown keys, negative or decreasing times and windows outside the run are errors naming the field.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from pydantic import Field, field_validator, model_validator

from ..errors import InputError
from ..model import LB_TO_KG, KneeModel, Participant, UnreachableAngleError
from ..model.validation import StrictModel, read_toml, validated
from ..plant import Disturbance
from .idprotocols import IdentificationProtocol, ProtocolFileError, identification_protocol_from_dict

__all__ = ["Protocol", "IsometricTest", "ProtocolFileError", "load_protocol", "builtin_protocols"]


class _Disturbance(StrictModel):
    t_s: float = Field(ge=0, allow_inf_nan=False)
    duration_s: float = Field(gt=0, le=10, allow_inf_nan=False)
    peak_Nm: float = Field(ge=-200, le=200, allow_inf_nan=False)


def _pairs(v: list[list[float]], what: str) -> list[list[float]]:
    for i, pair in enumerate(v):
        if len(pair) != 2:
            raise InputError(f"entry {i} must be a pair {what} (got {pair})")
    return v


class _Windows(StrictModel):
    transient: list[list[float]] = Field(default_factory=list)
    steady: list[list[float]] = Field(default_factory=list)
    current: list[float] | None = None

    @field_validator("current")
    @classmethod
    def _current(cls, v: list[float] | None) -> list[float] | None:
        if v is not None and len(v) != 2:
            raise InputError(f"must be a pair [start_s, end_s] (got {v})")
        return v

    @field_validator("transient", "steady")
    @classmethod
    def _ordered(cls, v: list[list[float]]) -> list[list[float]]:
        _pairs(v, "[start_s, end_s]")
        for i, (a, b) in enumerate(v):
            if not (math.isfinite(a) and math.isfinite(b) and 0 <= a < b):
                raise InputError(f"window {i} must satisfy 0 <= start < end (got [{a}, {b}])")
        spans = sorted(tuple(w) for w in v)
        for (a0, b0), (a1, b1) in zip(spans, spans[1:]):
            if a1 < b0:
                raise InputError(f"windows [{a0}, {b0}] and [{a1}, {b1}] overlap")
        return v


class _Isometric(StrictModel):
    angle_deg: float = Field(default=40.0, ge=0, le=120, allow_inf_nan=False)
    stimulation: float = Field(default=0.6, gt=0, le=1, allow_inf_nan=False)
    pre_s: float = Field(default=2.0, gt=0, le=60, allow_inf_nan=False)
    post_s: float = Field(default=30.0, gt=0, le=600, allow_inf_nan=False)


class _ProtocolFile(StrictModel):
    name: str = Field(min_length=1)
    description: str = ""
    duration_s: float = Field(gt=0, le=3600, allow_inf_nan=False)
    reference: list[list[float]] = Field(min_length=1)
    load_lb: float = Field(default=0.0, ge=0, le=100, allow_inf_nan=False)
    fatigue: bool = False
    terminal_angle_deg: float = Field(default=40.0, ge=0, le=120, allow_inf_nan=False)
    disturbance: list[_Disturbance] = Field(default_factory=list)
    windows: _Windows = Field(default_factory=_Windows)
    isometric: _Isometric | None = None
    motor: bool = False

    @field_validator("reference")
    @classmethod
    def _reference(cls, v: list[list[float]]) -> list[list[float]]:
        _pairs(v, "[start_s, angle_deg]")
        prev = -math.inf
        for i, (t, a) in enumerate(v):
            if not (math.isfinite(t) and t >= 0):
                raise InputError(f"entry {i}: start time must be >= 0 s (got {t})")
            if not t > prev:
                raise InputError(f"entry {i}: start times must increase (got {t} after {prev})")
            if not (math.isfinite(a) and 0 <= a <= 120):
                raise InputError(f"entry {i}: angle must be in [0, 120] deg (got {a})")
            prev = t
        return v

    @model_validator(mode="after")
    def _inside(self) -> _ProtocolFile:
        T = self.duration_s
        if self.motor and self.isometric is not None:
            raise InputError("`motor`: the isometric tests are the muscle's alone; a hybrid protocol has none")
        for i, (t, _) in enumerate(self.reference):
            if t >= T:
                raise InputError(f"reference entry {i} starts at {t} s, not before duration_s = {T} s")
        for kind in ("transient", "steady"):
            for i, (a, b) in enumerate(getattr(self.windows, kind)):
                if b > T + 1e-9:
                    raise InputError(f"windows.{kind}[{i}] = [{a}, {b}] ends after duration_s = {T} s")
        if self.windows.current is not None:
            a, b = self.windows.current
            if not 0 <= a < b <= T + 1e-9:
                raise InputError(f"windows.current = [{a}, {b}] must satisfy 0 <= start < end <= duration_s = {T}")
        for i, d in enumerate(self.disturbance):
            if d.t_s + d.duration_s > T:
                raise InputError(
                    f"disturbance[{i}] at {d.t_s} s lasting {d.duration_s} s ends after duration_s = {T} s"
                )
        return self


@dataclass(frozen=True)
class IsometricTest:
    """The isometric contraction tests around the fatigue regulation.

    Attributes
    ----------
    angle : float
        Angle at which the arm is locked [rad].
    stimulation : float
        Constant normalised stimulation of both tests [-].
    pre_s, post_s : float
        Lengths of the test before (peak torque) and after (NT-T integral) the regulation [s].
    """

    angle: float
    stimulation: float
    pre_s: float
    post_s: float


@dataclass(frozen=True)
class Protocol:
    """A protocol (SI units; see the module docstring for the file format).

    Attributes
    ----------
    name, description : str
        Identifier and free text.
    duration_s : float
        Length of the regulation phase [s].
    reference : tuple of (float, float)
        ``(start [s], angle [rad])``; no regulation before the first start.
    load_kg : float
        Mass added to the arm [kg] (the controller's model is told).
    fatigue : bool
        Fatigue state on in the plant.
    terminal_angle : float
        Angle of the NMPC's CARE terminal weight [rad].
    disturbances : tuple of Disturbance
        Taps on the arm.
    transient_windows, steady_windows : tuple of (float, float)
        Metric windows [s].
    current_window : (float, float)
        RMS-current window [s].
    isometric : IsometricTest or None
        Isometric tests around the regulation (fatigue sequence).
    source : str
        Where it was read from.
    motor : bool
        The machine has a knee motor beside the muscle (the hybrid leg; the file's ``motor = true``).
    """

    name: str
    description: str
    duration_s: float
    reference: tuple[tuple[float, float], ...]  # (start [s], angle [rad])
    load_kg: float
    fatigue: bool
    terminal_angle: float
    disturbances: tuple[Disturbance, ...]
    transient_windows: tuple[tuple[float, float], ...]
    steady_windows: tuple[tuple[float, float], ...]
    current_window: tuple[float, float]
    isometric: IsometricTest | None
    source: str = "built-in"
    motor: bool = False

    @property
    def start_s(self) -> float:
        """When regulation starts (stimulation off before) [s]."""
        return self.reference[0][0]

    def schedule_degrees(self) -> list[tuple[float, float | None]]:
        """The reference as ``(start [s], angle [deg] or None)`` from t = 0."""
        segs: list[tuple[float, float | None]] = []
        if self.start_s > 0:
            segs.append((0.0, None))
        segs += [(t, math.degrees(a)) for t, a in self.reference]
        return segs

    def check_for(self, participant: Participant) -> None:
        """Raise :class:`ProtocolFileError` naming the field if ``participant`` cannot hold a reference."""
        model = KneeModel(participant.params.with_load(self.load_kg))
        for i, (t, a) in enumerate(self.reference):
            try:
                model.equilibrium(a)
            except UnreachableAngleError as err:
                raise ProtocolFileError(
                    f"protocol {self.source}: field `reference[{i}]` ({math.degrees(a):g} deg at {t:g} s): "
                    f"participant {participant.name}: {err}"
                ) from None


def protocol_from_dict(data: dict[str, Any], source: str = "<dict>") -> Protocol:
    """Validate a parsed protocol file."""
    f = validated(_ProtocolFile, data, "protocol", source, ProtocolFileError)
    start = f.reference[0][0]
    current = tuple(f.windows.current) if f.windows.current else (start, f.duration_s)
    iso = None
    if f.isometric is not None:
        i = f.isometric
        iso = IsometricTest(math.radians(i.angle_deg), i.stimulation, i.pre_s, i.post_s)
    return Protocol(
        name=f.name,
        description=f.description,
        duration_s=f.duration_s,
        reference=tuple((t, math.radians(a)) for t, a in f.reference),
        load_kg=f.load_lb * LB_TO_KG,
        fatigue=f.fatigue,
        terminal_angle=math.radians(f.terminal_angle_deg),
        disturbances=tuple(Disturbance(d.t_s, d.duration_s, d.peak_Nm) for d in f.disturbance),
        transient_windows=tuple(tuple(w) for w in f.windows.transient),  # type: ignore[misc]
        steady_windows=tuple(tuple(w) for w in f.windows.steady),  # type: ignore[misc]
        current_window=tuple(current),  # type: ignore[arg-type]
        isometric=iso,
        source=source,
        motor=f.motor,
    )


def builtin_protocols() -> list[str]:
    """Names of the shipped protocols."""
    data = resources.files("fesmpc.experiments") / "data"
    return sorted(p.name[:-5] for p in data.iterdir() if p.name.endswith(".toml"))


def _from_dict(data: dict[str, Any], source: str) -> Protocol | IdentificationProtocol:
    if isinstance(data, dict) and "test" in data:  # an identification test (open-loop, see idprotocols)
        return identification_protocol_from_dict(data, source)
    return protocol_from_dict(data, source)


def load_protocol(name_or_path: str | os.PathLike[str]) -> Protocol | IdentificationProtocol:
    """Load a protocol: a closed-loop one (:class:`Protocol`) or an identification test
    (:class:`~fesmpc.experiments.idprotocols.IdentificationProtocol`, a file with a ``test`` key).

    Parameters
    ----------
    name_or_path : str or path
        A built-in name (``"regulation"``, ``"steps"``, ``"disturbance"``, ``"fatigue"``, ``"id-pendulum"``
        ...) or a path.
    """
    text = str(name_or_path)
    path = Path(text)
    if text in builtin_protocols() and not path.is_file():
        ref = resources.files("fesmpc.experiments") / "data" / f"{text}.toml"
        data = tomllib.loads(ref.read_text())
        return _from_dict(data, source=f"built-in:{text}")
    if not path.is_file():
        raise ProtocolFileError(
            f"unknown protocol {text!r}: give a built-in name ({', '.join(builtin_protocols())}) or a .toml file"
        )
    return _from_dict(read_toml(path, "protocol", ProtocolFileError), source=str(path))
