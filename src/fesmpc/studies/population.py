"""Populations of virtual participants: a base participant and distributions of its parameters, sampled with
a seed so that the same file and seed give the same participants on any machine.

A population is a TOML table (a file of its own, or ``[population]`` inside a study file)::

    name = "p1-like"
    base = "P1"                  # built-in name or participant file
    size = 200
    seed = 1
    [parameters]                 # participant-file names: [model] (theta_opt_deg in deg), I_thr_mA, I_sat_mA,
                                 # mu_min, T_fat_s, T_rec_s, and the sensors delay_s, noise_deg
    Fmax = { dist = "normal", mean = 1161.4, sd = 120, low = 800, high = 1600 }
    Ta = { dist = "lognormal", median = 0.16, sigma = 0.2 }
    k1 = { dist = "uniform", low = 2.0, high = 12.0 }
    delay_s = 0.03               # a constant
    [correlations]               # optional: correlation of the normal scores (a Gaussian copula)
    "Fmax,Ta" = 0.3

Distributions: ``normal`` (``mean``, ``sd``), ``lognormal`` (``median``, ``sigma`` of the log), ``uniform``
(``low``, ``high``); ``low`` / ``high`` truncate a normal or lognormal (by the inverse CDF on the truncated
range, so no draw is rejected and the stream of random numbers never depends on the values). Correlations enter
through the normal scores: ``z = L e`` with ``L`` the Cholesky factor of the correlation matrix and ``e`` the
seeded standard normals, then ``x = F^-1(Phi(z))`` per parameter.

Instead of distributions, ``participants = ["P1", "P2", "P3"]`` makes a *degenerate* population of those
participants as they are (the chapter's three: a study of it reproduces ``fesmpc reproduce``).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Any, Literal

import numpy as np
from pydantic import Field, ValidationError, model_validator
from scipy import stats

from ..errors import InputError
from ..model import Participant, load_participant
from ..model.validation import StrictModel, validated

__all__ = [
    "Population",
    "SampledParticipant",
    "PopulationFileError",
    "population_from_dict",
    "SAMPLED_NAMES",
    "build_participant",
]

_MODEL = (
    "J",
    "m",
    "l",
    "k1",
    "k2",
    "k3",
    "B1",
    "B2",
    "B3",
    "Fmax",
    "theta_opt_deg",
    "w",
    "Ta",
    "r0",
    "r1",
    "r2",
    "c1",
    "c2",
)
#: Names a population may sample (as in a participant file, plus the sensors of the simulated leg).
SAMPLED_NAMES: tuple[str, ...] = _MODEL + (
    "I_thr_mA",
    "I_sat_mA",
    "mu_min",
    "T_fat_s",
    "T_rec_s",
    "delay_s",
    "noise_deg",
)


def participant_identity(name_or_path: str) -> str:
    """What a participant *is*, for trial keys: a hash of its file's text (built-in or user file), so the key
    does not depend on the folder it is read from, and changes when the file does.

    Parameters
    ----------
    name_or_path : str
        Built-in name or participant file.
    """
    from importlib import resources
    from pathlib import Path

    p = load_participant(name_or_path)
    if p.source == "built-in":
        text = (resources.files("fesmpc.model") / "data" / f"{name_or_path}.toml").read_text()
    else:
        text = Path(p.source).read_text()
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class PopulationFileError(InputError):
    """A population is invalid; the message names the field."""


class _Dist(StrictModel):
    dist: Literal["normal", "lognormal", "uniform"]
    mean: float | None = Field(default=None, allow_inf_nan=False)
    sd: float | None = Field(default=None, gt=0, allow_inf_nan=False)
    median: float | None = Field(default=None, gt=0, allow_inf_nan=False)
    sigma: float | None = Field(default=None, gt=0, allow_inf_nan=False)
    low: float | None = Field(default=None, allow_inf_nan=False)
    high: float | None = Field(default=None, allow_inf_nan=False)

    @model_validator(mode="after")
    def _shape(self) -> _Dist:
        need = {"normal": ("mean", "sd"), "lognormal": ("median", "sigma"), "uniform": ("low", "high")}[self.dist]
        missing = [k for k in need if getattr(self, k) is None]
        if missing:
            raise InputError(f"`{missing[0]}` is required for dist = {self.dist!r} (it needs {' and '.join(need)})")
        extra = [k for k in ("mean", "sd", "median", "sigma") if getattr(self, k) is not None and k not in need]
        if extra:
            raise InputError(f"`{extra[0]}` does not belong to dist = {self.dist!r} (it takes {' and '.join(need)})")
        if self.low is not None and self.high is not None and not self.low < self.high:
            raise InputError(f"`low` must be below high (got low={self.low}, high={self.high})")
        return self

    def frozen(self) -> Any:
        """The frozen scipy distribution (``scipy.stats`` has no type information: ``Any`` here)."""
        if self.dist == "normal":
            return stats.norm(self.mean, self.sd)
        if self.dist == "lognormal":
            return stats.lognorm(self.sigma, scale=self.median)
        assert self.low is not None and self.high is not None  # _shape requires both for a uniform
        return stats.uniform(self.low, self.high - self.low)


def _parse(name: str, v: Any) -> _Dist | float:
    """A parameter's entry: a number (a constant) or a distribution table."""
    if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
        return float(v)
    if not isinstance(v, dict):
        raise InputError(f"`parameters.{name}` must be a number or a table {{ dist = ..., ... }} (got {v!r})")
    try:
        return _Dist.model_validate(v)
    except ValidationError as err:
        e = err.errors()[0]
        where = ".".join(str(x) for x in e["loc"])
        msg = str(e.get("ctx", {}).get("error", e["msg"]))
        raise InputError(f"`parameters.{name}{'.' + where if where else ''}`: {msg}") from None


class _PopulationFile(StrictModel):
    name: str = Field(min_length=1)
    description: str = ""
    base: str | None = None
    size: int | None = Field(default=None, ge=1, le=1_000_000)
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    parameters: dict[str, Any] = Field(default_factory=dict)
    correlations: dict[str, float] = Field(default_factory=dict)
    participants: list[str] | None = None

    @model_validator(mode="after")
    def _kind(self) -> _PopulationFile:
        if self.participants is not None:
            if self.base is not None or self.size is not None or self.parameters or self.correlations:
                raise InputError(
                    "`participants` makes a degenerate population: leave out base, size, parameters and correlations"
                )
            if not self.participants:
                raise InputError("`participants` must name at least one participant")
            return self
        if self.base is None or self.size is None:
            raise InputError("`base` and `size` are required (or give `participants` for a degenerate population)")
        for name, v in self.parameters.items():
            if name not in SAMPLED_NAMES:
                raise InputError(f"`parameters.{name}`: unknown parameter (allowed: {', '.join(SAMPLED_NAMES)})")
            _parse(name, v)
        for key, r in self.correlations.items():
            pair = [p.strip() for p in key.split(",")]
            if len(pair) != 2 or pair[0] == pair[1]:
                raise InputError(f"`correlations.{key}`: a key is two parameter names separated by a comma")
            for p in pair:
                if not isinstance(self.parameters.get(p), dict):
                    raise InputError(f"`correlations.{key}`: {p!r} is not a sampled (distributed) parameter")
            if not -1.0 < r < 1.0:
                raise InputError(f"`correlations.{key}` must be in (-1, 1), got {r}")
        return self


def _truncated(spec: tuple[Any, float, float], u: np.ndarray) -> np.ndarray:
    """The ``u``-quantiles (each 0 < u < 1) of a distribution truncated to ``[lo, hi]``, computed from the tail
    the window lies in (the survival function above the median), so that a window far in a tail stays inside
    it. The window's probabilities are computed once for all of ``u``; each quantile is the same elementwise
    computation as for one ``u`` alone."""
    dist, lo, hi = spec
    if dist.cdf(lo) > 0.5:  # upper tail: work with the survival function, which keeps its precision there
        slo, shi = dist.sf(lo), dist.sf(hi)
        x = dist.isf(slo - u * (slo - shi))
    else:
        flo, fhi = dist.cdf(lo), dist.cdf(hi)
        x = dist.ppf(flo + u * (fhi - flo))
    return np.minimum(np.maximum(x, lo), hi)


@dataclass(frozen=True)
class SampledParticipant:
    """One member of a population.

    Attributes
    ----------
    index : int
        Position in the population (0-based).
    values : dict
        The sampled values, by the names of :data:`SAMPLED_NAMES` (participant-file units).
    base : str
        The base participant (name or file).
    name : str
        ``<population>-<index>`` (or the participant's own name in a degenerate population).
    """

    index: int
    values: dict[str, float]
    base: str
    name: str

    def participant(self) -> Participant:
        """The participant: the base with the sampled values (its virtual profile without random spread: the
        population's distributions are the mismatch)."""
        return build_participant(self.base, self.values, self.name)


def build_participant(base: str, values: dict[str, float], name: str) -> Participant:
    """The base participant with ``values`` (participant-file names and units) in place.

    Parameters
    ----------
    base : str
        Built-in name or participant file.
    values : dict
        Values by the names of :data:`SAMPLED_NAMES`.
    name : str
        Name of the result.
    """
    p = load_participant(base)
    if not values:
        return p
    model = {k: v for k, v in values.items() if k in _MODEL and k != "theta_opt_deg"}
    if "theta_opt_deg" in values:
        model["theta_opt"] = math.radians(values["theta_opt_deg"])
    for k, name_ in (("mu_min", "mu_min"), ("T_fat_s", "T_fat"), ("T_rec_s", "T_rec")):
        if k in values:
            model[name_] = values[k]
    try:
        params = replace(p.params, **model)
        s = p.stimulation
        thr, sat = values.get("I_thr_mA", s.I_thr_mA), values.get("I_sat_mA", s.I_sat_mA)
        if not 0 < thr < sat:
            raise InputError(f"needs 0 < I_thr_mA < I_sat_mA (got {thr:g}, {sat:g})")
        stim = replace(s, I_thr_mA=thr, I_sat_mA=sat, I_max_mA=min(s.I_max_mA, sat))
        for k, lo, hi, unit in (("delay_s", 0.0, 0.2, "s"), ("noise_deg", 0.0, 5.0, "deg")):
            if k in values and not lo <= values[k] <= hi:
                raise InputError(f"`{k}` must be in [{lo:g}, {hi:g}] {unit}, got {values[k]!r}")
        virtual = replace(
            p.virtual,
            param_spread=0.0,
            static_spread=0.0,
            param_scale={},
            delay_s=values.get("delay_s", p.virtual.delay_s),
            noise_deg=values.get("noise_deg", p.virtual.noise_deg),
        )
    except InputError as err:
        raise InputError(f"participant {name}: {err}") from None
    return replace(
        p,
        name=name,
        params=params,
        stimulation=stim,
        virtual=virtual,
        description=f"sampled from {base}",
        source=f"population:{name}",
    )


@dataclass(frozen=True)
class Population:
    """A validated population (see the module docstring).

    Attributes
    ----------
    name : str
        Identifier.
    base : str or None
        Base participant (None for a degenerate population).
    size : int
        Number of participants.
    seed : int
        Seed of the sampler.
    distributions : dict
        Sampled parameters: name to a frozen scipy distribution and its truncation ``(low, high)``.
    constants : dict
        Parameters set to one value for everyone.
    correlation : ndarray
        Correlation matrix of the normal scores of the sampled parameters (in ``distributions``' order).
    participants : tuple of str or None
        The members of a degenerate population.
    definition : str
        A hash of what defines the members (the validated table, the base participant's file): with a
        member's index, what a trial key is made of (not the sampled floats, whose last bits could differ
        between machines).
    """

    name: str
    base: str | None
    size: int
    seed: int
    distributions: dict[str, tuple[Any, float, float]]
    constants: dict[str, float]
    correlation: np.ndarray
    participants: tuple[str, ...] | None = None
    definition: str = ""

    def sample(self) -> list[SampledParticipant]:
        """The members, in order (the same for the same population, seed, numpy and scipy)."""
        return list(self._members)

    @cached_property
    def _members(self) -> tuple[SampledParticipant, ...]:
        """The members, drawn once per population (validation, the trial list and the keys all use them)."""
        if self.participants is not None:
            return tuple(
                SampledParticipant(i, {}, name, load_participant(name).name) for i, name in enumerate(self.participants)
            )
        assert self.base is not None  # a population that is not degenerate has a base
        base = self.base
        names = sorted(self.distributions)  # the file's order of parameters does not change the members
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x5EED]))
        e = rng.standard_normal((self.size, len(names)))
        z = e @ np.linalg.cholesky(self.correlation).T if names else e
        u = stats.norm.cdf(z)
        columns = [_truncated(self.distributions[n], u[:, j]) for j, n in enumerate(names)]
        out = []
        for i in range(self.size):
            values = dict(self.constants)
            for n, column in zip(names, columns):
                values[n] = float(column[i])
            out.append(SampledParticipant(i, values, base, f"{self.name}-{i:04d}"))
        return tuple(out)


def population_from_dict(data: dict[str, Any], source: str = "<dict>") -> Population:
    """Validate a population table.

    Parameters
    ----------
    data : dict
        The parsed TOML table.
    source : str
        Where it came from (for messages).
    """
    f = validated(_PopulationFile, data, "population", source, PopulationFileError)

    def named(field: str, name: str) -> str:
        try:
            return participant_identity(name)
        except InputError as err:
            raise PopulationFileError(f"invalid population file {source}: field `{field}`: {err}") from None

    if f.participants is not None:
        ids = [named(f"participants[{i}]", n) for i, n in enumerate(f.participants)]
        definition = hashlib.sha256(json.dumps({"participants": ids}).encode()).hexdigest()[:16]
        return Population(
            f.name, None, len(f.participants), f.seed, {}, {}, np.eye(0), tuple(f.participants), definition
        )
    assert f.base is not None and f.size is not None  # _PopulationFile._kind requires both without participants
    table = f.model_dump()
    table["base"] = named("base", f.base)
    table.pop("description", None)
    definition = hashlib.sha256(json.dumps(table, sort_keys=True).encode()).hexdigest()[:16]
    parsed = {n: _parse(n, v) for n, v in f.parameters.items()}
    dists = {
        n: (d.frozen(), -math.inf if d.low is None else d.low, math.inf if d.high is None else d.high)
        for n, d in parsed.items()
        if isinstance(d, _Dist)
    }
    consts = {n: float(d) for n, d in parsed.items() if not isinstance(d, _Dist)}
    names = sorted(dists)
    corr = np.eye(len(names))
    for key, r in f.correlations.items():
        a, b = (p.strip() for p in key.split(","))
        i, j = names.index(a), names.index(b)
        if corr[i, j] != 0:
            raise PopulationFileError(
                f"invalid population file {source}:\n  field `correlations.{key}`: the pair {a}, {b} is given twice"
            )
        corr[i, j] = corr[j, i] = r
    for n, (dist, lo, hi) in dists.items():
        if not max(dist.cdf(hi) - dist.cdf(lo), dist.sf(lo) - dist.sf(hi)) > 0:
            raise PopulationFileError(
                f"invalid population file {source}:\n  field `parameters.{n}`: the window "
                f"[{lo:g}, {hi:g}] holds almost none of the distribution"
            )
    if names and np.linalg.eigvalsh(corr).min() <= 0:
        raise PopulationFileError(
            f"invalid population file {source}:\n  field `correlations`: the correlation "
            "matrix is not positive definite"
        )
    pop = Population(
        f.name,
        f.base,
        f.size,
        f.seed,
        dists,
        consts,
        corr,
        definition=definition,
    )
    try:
        pop.sample()[0].participant()  # a value no participant can have is found now, naming the field
    except InputError as err:
        raise PopulationFileError(f"invalid population file {source}: {err}") from None
    return pop
