"""Identification protocols as data: open-loop current schedules with the leg free, released or locked.

An identification protocol is a TOML file like the chapter's protocols (the six of the battery ship as
built-ins, ``id-pendulum`` ... ``id-fatigue``), told apart by its ``test`` key::

    name = "id-recruitment"
    test = "recruitment"          # pendulum | recruitment | force_angle | activation | dynamic | fatigue
    fatigue = false               # the simulated leg's fatigue state evolves
    [[phase]]
    setup = "locked"              # locked (isometric, torque measured) | release | free
    angle_deg = 40.0              # lock angle, or the angle the leg is lifted to and released from
    staircase = { start_s = 1.0, first_mA = 4.0, step_mA = 4.0, on_s = 2.0, rest_s = 2.0 }

A phase has a ``setup`` and at most one stimulation schedule (none: no stimulation):

- ``current_mA = [[t_s, mA], ...]``: piecewise constant from ``t_s`` into the phase (0 mA before the first);
- ``staircase``: from ``first_mA`` in steps of ``step_mA`` up to ``top_mA`` (default: the participant's
  current limit ``I_max_mA``, the comfortable maximum), each level ``on_s`` then ``rest_s`` at 0 mA; the
  phase lasts as long as the staircase (no ``duration_s``);
- ``random``: from ``start_s`` to the end of the phase, levels drawn uniformly in ``[low_u, high_u]`` (the
  participant file's normalised stimulation, i.e. around an operating point between its threshold and
  saturation) and each held for a time drawn in ``[min_hold_s, max_hold_s]``, seeded by ``seed``.

Setups: ``locked`` locks the arm at ``angle_deg`` (the load cell measures the extension torque);
``release`` has the leg lifted to ``angle_deg`` and let go at the start of the phase (a pendulum drop; on a
rig the experimenter does it and the fit finds the moment of release); ``free`` leaves the leg free where it
is (at rest, lowered, if the previous phase was locked). Currents are in mA because a new participant's
threshold is what the battery measures; any current above the participant's limit is an error naming the
field, never clipped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import Field, model_validator

from ..defaults import DT_S
from ..errors import InputError
from ..model import Participant
from ..model.validation import StrictModel, validated

__all__ = ["IdentificationProtocol", "Phase", "TESTS", "ProtocolFileError", "identification_protocol_from_dict"]

#: The identification tests, in the order of the battery.
TESTS: tuple[str, ...] = ("pendulum", "recruitment", "force_angle", "activation", "dynamic", "fatigue")


class ProtocolFileError(InputError):
    """A protocol file (a chapter's protocol or an identification test; see
    :mod:`~fesmpc.experiments.protocols`) is invalid or does not fit a participant; the message names the field.
    """


class _Staircase(StrictModel):
    start_s: float = Field(default=1.0, ge=0, le=60, allow_inf_nan=False)
    first_mA: float = Field(gt=0, le=150, allow_inf_nan=False)
    step_mA: float = Field(gt=0, le=50, allow_inf_nan=False)
    top_mA: float | None = Field(default=None, gt=0, le=150, allow_inf_nan=False)
    on_s: float = Field(ge=0.05, le=60, allow_inf_nan=False)
    rest_s: float = Field(ge=0, le=600, allow_inf_nan=False)

    @model_validator(mode="after")
    def _top(self) -> _Staircase:
        if self.top_mA is not None and self.top_mA < self.first_mA:
            raise InputError(f"`top_mA` ({self.top_mA}) must not be below first_mA ({self.first_mA})")
        return self


class _Random(StrictModel):
    start_s: float = Field(default=0.0, ge=0, allow_inf_nan=False)
    low_u: float = Field(ge=0, le=1, allow_inf_nan=False)
    high_u: float = Field(gt=0, le=1, allow_inf_nan=False)
    min_hold_s: float = Field(gt=0, le=60, allow_inf_nan=False)
    max_hold_s: float = Field(gt=0, le=60, allow_inf_nan=False)
    seed: int = Field(default=0, ge=0)

    @model_validator(mode="after")
    def _order(self) -> _Random:
        if not self.low_u < self.high_u:
            raise InputError(f"`low_u` must be below high_u (got low_u={self.low_u}, high_u={self.high_u})")
        if not self.min_hold_s <= self.max_hold_s:
            raise InputError(f"`min_hold_s` must not exceed max_hold_s (got {self.min_hold_s} > {self.max_hold_s})")
        return self


class _Phase(StrictModel):
    setup: Literal["locked", "release", "free"]
    angle_deg: float | None = Field(default=None, ge=2, le=115, allow_inf_nan=False)  # the supervisor's safe range
    duration_s: float | None = Field(default=None, gt=0, le=1800, allow_inf_nan=False)
    current_mA: list[list[float]] | None = None
    staircase: _Staircase | None = None
    random: _Random | None = None

    @model_validator(mode="after")
    def _consistent(self) -> _Phase:
        if self.setup in ("locked", "release") and self.angle_deg is None:
            raise InputError(f"`angle_deg` is required with setup = {self.setup!r} (the lock or release angle)")
        if self.setup == "free" and self.angle_deg is not None:
            raise InputError("`angle_deg` has no meaning with setup = 'free' (the leg is where it is)")
        given = [k for k in ("current_mA", "staircase", "random") if getattr(self, k) is not None]
        if len(given) > 1:
            raise InputError(f"`{given[1]}`: a phase has one stimulation schedule, got {' and '.join(given)}")
        if self.staircase is not None:
            if self.duration_s is not None:
                raise InputError("`duration_s`: a staircase phase lasts as long as its staircase; leave it out")
        elif self.duration_s is None:
            raise InputError("`duration_s` is required (except in a staircase phase)")
        if self.current_mA is not None:
            prev = -math.inf
            for i, pair in enumerate(self.current_mA):
                if len(pair) != 2:
                    raise InputError(f"`current_mA` entry {i} must be a pair [t_s, mA] (got {pair})")
                t, c = pair
                if not (math.isfinite(t) and 0 <= t < self.duration_s and t > prev):  # type: ignore[operator]
                    raise InputError(
                        f"`current_mA` entry {i}: times must increase within the phase's "
                        f"[0, {self.duration_s}) s (got {t})"
                    )
                if not (math.isfinite(c) and 0 <= c <= 150):
                    raise InputError(f"`current_mA` entry {i}: current must be in [0, 150] mA (got {c})")
                prev = t
        if self.random is not None and self.random.start_s >= self.duration_s:  # type: ignore[operator]
            raise InputError(f"`random.start_s` = {self.random.start_s} s is not inside the phase")
        return self


class _IdFile(StrictModel):
    name: str = Field(min_length=1)
    test: Literal["pendulum", "recruitment", "force_angle", "activation", "dynamic", "fatigue"]
    description: str = ""
    fatigue: bool = False
    phase: list[_Phase] = Field(min_length=1)

    @model_validator(mode="after")
    def _needs(self) -> _IdFile:
        locked = [p.setup == "locked" for p in self.phase]
        if self.test in ("recruitment", "force_angle", "activation", "fatigue") and not any(locked):
            raise InputError(f"`phase`: a {self.test} test measures torque, so it needs a locked phase")
        if self.test in ("pendulum", "dynamic") and any(locked):
            raise InputError(f"`phase`: a {self.test} test moves the leg, so none of its phases may be locked")
        if self.test == "pendulum" and not any(p.setup == "release" for p in self.phase):
            raise InputError("`phase`: a pendulum test needs at least one release")
        return self


@dataclass(frozen=True)
class Phase:
    """One phase of an identification protocol (SI units).

    Attributes
    ----------
    setup : {"locked", "release", "free"}
        Arm locked at ``angle``; leg lifted to ``angle`` and released; leg free where it is.
    angle : float or None
        Lock or release angle [rad].
    duration_s : float or None
        Length [s] (None for a staircase phase: it follows from the staircase and the current limit).
    schedule : dict or None
        The stimulation schedule as parsed (``{"current_mA": [...]}``, ``{"staircase": {...}}`` or
        ``{"random": {...}}``); None: no stimulation.
    """

    setup: str
    angle: float | None
    duration_s: float | None
    schedule: dict[str, Any] | None

    def currents_mA(self, participant: Participant, dt: float) -> np.ndarray:
        """The current of every sample of the phase for ``participant`` [mA] (one value per period ``dt``).

        Parameters
        ----------
        participant : Participant
            Gives the current limit (the staircase's default top) and the range of ``random`` levels.
        dt : float
            Sampling period [s].
        """
        sched = self.schedule or {}
        if "staircase" in sched:
            s = sched["staircase"]
            top = s["top_mA"] if s["top_mA"] is not None else participant.stimulation.I_max_mA
            if s["first_mA"] > top:  # a staircase that would start above its top is refused, never clipped
                raise InputError(
                    f"staircase `first_mA` = {s['first_mA']:g} mA is above its top, {top:g} mA "
                    f"(participant {participant.name}'s limit I_max_mA unless top_mA is given)"
                )
            levels = list(np.arange(s["first_mA"], top - 1e-9, s["step_mA"])) + [top]
            n_on, n_rest = int(round(s["on_s"] / dt)), int(round(s["rest_s"] / dt))
            parts = [np.zeros(int(round(s["start_s"] / dt)))]
            for c in levels:
                parts += [np.full(n_on, float(c)), np.zeros(n_rest)]
            return np.concatenate(parts)
        n = int(round(self.duration_s / dt))  # type: ignore[operator]
        out = np.zeros(n)
        t = np.arange(n) * dt
        if "current_mA" in sched:
            for t0, c in sched["current_mA"]:
                out[t >= t0 - 1e-9] = c
        elif "random" in sched:
            r = sched["random"]
            rng = np.random.default_rng(r["seed"])
            k = int(round(r["start_s"] / dt))
            while k < n:
                hold = int(round(rng.uniform(r["min_hold_s"], r["max_hold_s"]) / dt))
                u = rng.uniform(r["low_u"], r["high_u"])
                out[k : k + max(hold, 1)] = float(participant.stimulation.current_mA(u))
                k += max(hold, 1)
        return out


@dataclass(frozen=True)
class IdentificationProtocol:
    """An identification test (see the module docstring for the file format).

    Attributes
    ----------
    name, description : str
        Identifier and free text.
    test : str
        Which test of :data:`TESTS` the data serve.
    fatigue : bool
        The simulated leg's fatigue state evolves.
    phases : tuple of Phase
        The phases, in order.
    source : str
        Where it was read from.
    """

    name: str
    description: str
    test: str
    fatigue: bool
    phases: tuple[Phase, ...]
    source: str = "built-in"

    #: The loop's metric windows do not apply: there is no reference.
    isometric = None

    @property
    def locked(self) -> bool:
        """Whether any phase locks the arm (the test needs a torque channel)."""
        return any(p.setup == "locked" for p in self.phases)

    def currents_mA(self, participant: Participant, dt: float) -> list[np.ndarray]:
        """Per phase, the current of every sample [mA] (see :meth:`Phase.currents_mA`).

        Parameters
        ----------
        participant : Participant
            Whose limit and current range.
        dt : float
            Sampling period [s].
        """
        return [p.currents_mA(participant, dt) for p in self.phases]

    def check_for(self, participant: Participant, dt: float = DT_S) -> None:
        """Raise :class:`~fesmpc.errors.InputError` naming the phase if a current exceeds the participant's
        limit ``I_max_mA`` (a protocol never sends more; nothing is clipped).

        Parameters
        ----------
        participant : Participant
            Whose limit.
        dt : float
            Sampling period [s].
        """
        limit = participant.stimulation.I_max_mA
        for i, phase in enumerate(self.phases):
            try:
                c = phase.currents_mA(participant, dt)
            except InputError as err:
                raise InputError(f"protocol {self.source}: field `phase[{i}]`: {err}") from None
            if c.size and c.max() > limit + 1e-9:
                raise InputError(
                    f"protocol {self.source}: field `phase[{i}]` asks for {c.max():g} mA, above participant "
                    f"{participant.name}'s limit I_max_mA = {limit:g} mA (lower the schedule or leave "
                    "`top_mA` out: the staircase then stops at the limit)"
                )


def identification_protocol_from_dict(data: dict[str, Any], source: str = "<dict>") -> IdentificationProtocol:
    """Validate a parsed identification protocol file.

    Parameters
    ----------
    data : dict
        The parsed TOML.
    source : str
        Where it came from (for messages).
    """
    f = validated(_IdFile, data, "protocol", source, ProtocolFileError)
    phases = []
    for p in f.phase:
        sched = None
        for key in ("current_mA", "staircase", "random"):
            value = getattr(p, key)
            if value is not None:
                sched = {key: value if isinstance(value, list) else value.model_dump()}
        phases.append(Phase(p.setup, None if p.angle_deg is None else math.radians(p.angle_deg), p.duration_s, sched))
    return IdentificationProtocol(f.name, f.description, f.test, f.fatigue, tuple(phases), source)
