"""Study files: a population, protocols, controllers with their settings, seeds; the trials are their cross
product, each identified by a stable key.

::

    name = "example"
    population = "population.toml"   # a file (relative to this one), or a [population] table here
    protocols = ["regulation", "steps"]
    plant = "virtual"                # exact | virtual (delay, encoder and noise of each participant)
    model = "nominal"                # the controller's model: the base participant (nominal) or the member's own
    seeds = [0]
    metrics = ["ssrms_max_deg", "rms_current_mA"]     # optional; default: all of METRICS
    trial_timeout_s = 1800           # optional: a trial running longer on a local worker is a failed row
    [[controller]]
    name = "nmpc-5"                  # optional label (default: kind and settings)
    kind = "nmpc"                    # nmpc | pid | lqr; knee motor: switching-pid | switching-nmpc | hybrid-nmpc
    iterations = 5                   # nmpc: iterations, step, terminal, preview, observer, fatigue_weight;
                                     # switching-nmpc: iterations, step; hybrid-nmpc: also motor_weight, fatigue_weight
    [tolerances]                     # optional: the report's "fraction within"
    ssrms_max_deg = 2.0
    [output]
    series_participants = [0]        # save the time series of these members' trials

The key of a trial is a hash of everything that defines it: the population's definition (its table and the
base participant's file text) and the member's index, the protocol's file text, the controller's label and
settings, plant, model and seed; not paths or sampled floats, so a rerun from another folder or machine
recognises the trials already done, and editing a file changes the keys it defines.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, model_validator

from ..errors import InputError
from ..experiments.protocols import load_protocol
from ..model.validation import StrictModel, read_toml, validated
from .population import Population, population_from_dict
from .trial import HYBRID_METRICS

__all__ = [
    "Study",
    "TrialSpec",
    "ControllerSpec",
    "StudyFileError",
    "load_study",
    "METRICS",
    "HYBRID_METRICS",
    "EXAMPLE",
    "NMPC_SETTINGS",
    "KIND_SETTINGS",
]

#: Metrics a trial row can keep.
METRICS: tuple[str, ...] = (
    "ssrms_max_deg",
    "ssrms_mean_deg",
    "transient_rms_max_deg",
    "transient_rms_mean_deg",
    "ssrms_deg",
    "transient_rms_deg",
    "rms_current_mA",
    "ntt_s",
    "peak_torque_Nm",
    "stop_reason",
)
_KNOWN_METRICS = METRICS + HYBRID_METRICS


class StudyFileError(InputError):
    """A study file is invalid; the message names the field."""


#: Default longest time of one trial on a local worker [s]: the longest built-in protocol takes under a minute
#: (the hybrid one, 240 s simulated, 10 s); half an hour is a trial that hangs.
DEFAULT_TRIAL_TIMEOUT_S = 1800.0
#: The NMPC's settings a study's controller may give.
NMPC_SETTINGS: tuple[str, ...] = ("iterations", "step", "terminal", "preview", "observer", "fatigue_weight")
#: The settings each kind of controller takes (the others take none).
KIND_SETTINGS: dict[str, tuple[str, ...]] = {
    "nmpc": NMPC_SETTINGS,
    "switching-nmpc": ("iterations", "step"),
    "hybrid-nmpc": ("iterations", "step", "motor_weight", "fatigue_weight"),
}
_ALL_SETTINGS: tuple[str, ...] = NMPC_SETTINGS + ("motor_weight",)


class _Controller(StrictModel):
    name: str | None = Field(default=None, min_length=1)
    kind: Literal["nmpc", "pid", "lqr", "switching-pid", "switching-nmpc", "hybrid-nmpc"]
    iterations: int = Field(default=5, ge=1, le=1000)
    step: Literal["adaptive", "bb", "newton"] = "adaptive"
    terminal: Literal["fixed", "per_reference"] = "fixed"
    preview: bool = False
    observer: Literal["none", "offset", "fatigue"] = "none"
    fatigue_weight: float | None = Field(default=None, ge=0, allow_inf_nan=False)
    motor_weight: float | None = Field(default=None, gt=0, allow_inf_nan=False)

    @model_validator(mode="after")
    def _settings_of_the_kind(self) -> _Controller:
        allowed = KIND_SETTINGS.get(self.kind, ())
        extra = sorted((self.model_fields_set & set(_ALL_SETTINGS)) - set(allowed))
        if extra and not allowed:
            raise InputError(f"`{extra[0]}` is an NMPC setting; a {self.kind!r} controller has none")
        if extra:
            raise InputError(f"`{extra[0]}` is no setting of a {self.kind!r} controller (it has {', '.join(allowed)})")
        if self.kind == "nmpc" and self.fatigue_weight is not None and self.observer != "fatigue":
            raise InputError('`fatigue_weight` needs observer = "fatigue"')
        return self

    def settings(self) -> dict[str, Any]:
        """The settings a trial runs with (the observer's only where one is set: the keys of studies written
        before observers existed stay the same)."""
        if self.kind != "nmpc":
            d = {"kind": self.kind} | {k: getattr(self, k) for k in KIND_SETTINGS.get(self.kind, ())}
            return {k: v for k, v in d.items() if v is not None}
        d = self.model_dump(exclude={"name", "motor_weight"})
        if d["observer"] == "none":
            del d["observer"]
        if d["fatigue_weight"] is None:
            del d["fatigue_weight"]
        return d


class _Output(StrictModel):
    series_participants: list[int] = Field(default_factory=list)


class _StudyFile(StrictModel):
    name: str = Field(min_length=1)
    description: str = ""
    population: str | dict[str, Any]
    protocols: list[str] = Field(min_length=1)
    plant: Literal["exact", "virtual"] = "virtual"
    model: Literal["nominal", "own"] = "nominal"
    seeds: list[int] = Field(default_factory=lambda: [0], min_length=1)
    metrics: list[str] | None = None
    controller: list[_Controller] = Field(min_length=1)
    tolerances: dict[str, float] = Field(default_factory=dict)
    output: _Output = Field(default_factory=_Output)
    trial_timeout_s: float = Field(default=DEFAULT_TRIAL_TIMEOUT_S, gt=0, le=86400, allow_inf_nan=False)

    @model_validator(mode="after")
    def _check(self) -> _StudyFile:
        for m in self.metrics or []:
            if m not in _KNOWN_METRICS:
                raise InputError(f"`metrics`: unknown metric {m!r} (allowed: {', '.join(_KNOWN_METRICS)})")
        for m, tol in self.tolerances.items():
            if m not in _KNOWN_METRICS or m in ("ssrms_deg", "transient_rms_deg", "stop_reason"):
                raise InputError(f"`tolerances.{m}`: not a scalar metric (allowed: ssrms_max_deg, rms_current_mA, ...)")
            if not (math.isfinite(tol) and tol >= 0):  # a NaN bound: no participant within it, silently
                raise InputError(f"`tolerances.{m}` must be a finite number >= 0 (the metric's bound), got {tol!r}")
        if any(not 0 <= s <= 2**31 - 1 for s in self.seeds):
            raise InputError("`seeds` must be integers in [0, 2^31 - 1]")
        labels = [_label(c) for c in self.controller]
        if len(set(labels)) != len(labels):
            raise InputError(f"`controller`: two controllers have the same label ({', '.join(labels)}); name them")
        for name, items in (("seeds", self.seeds), ("protocols", self.protocols)):
            if len(set(items)) != len(items):
                raise InputError(f"`{name}` lists an entry twice ({items}): each trial would run twice")
        settings = [json.dumps(c.settings(), sort_keys=True) for c in self.controller]
        if len(set(settings)) != len(settings):
            raise InputError("`controller`: two controllers have the same settings (under different names)")
        for m in self.tolerances:
            if self.metrics is not None and m not in self.metrics:
                raise InputError(f"`tolerances.{m}`: the metric is not kept (add it to `metrics`)")
        return self


def _label(c: _Controller) -> str:
    if c.name:
        return c.name
    if c.kind in ("switching-nmpc", "hybrid-nmpc"):
        return (
            f"{c.kind}-{c.iterations}-{c.step}"
            + ("" if c.motor_weight is None else f"-m{c.motor_weight:g}")
            + ("" if c.fatigue_weight is None else f"-w{c.fatigue_weight:g}")
        )
    if c.kind != "nmpc":
        return c.kind
    return (
        f"nmpc-{c.iterations}-{c.step}"
        + ("" if c.observer == "none" else f"-{c.observer}")
        + ("" if c.fatigue_weight is None else f"-w{c.fatigue_weight:g}")
    )


@dataclass(frozen=True)
class ControllerSpec:
    """A controller of a study.

    Attributes
    ----------
    label : str
        Its name in the results.
    settings : dict
        ``kind`` and, for the NMPC, ``iterations``, ``step``, ``terminal``, ``preview`` (and ``observer``,
        ``fatigue_weight`` where set); for the hybrid controllers their settings (:data:`KIND_SETTINGS`).
    """

    label: str
    settings: dict[str, Any]


@dataclass(frozen=True)
class TrialSpec:
    """One trial (plain data: it travels to the workers as it is).

    Attributes
    ----------
    key : str
        Stable identifier.
    fields : dict
        ``participant`` (index), ``member`` (name), ``base``, ``values`` (sampled), ``protocol``,
        ``controller`` (label), ``settings``, ``plant``, ``model``, ``seed``, ``series_dir`` (or None).
    """

    key: str
    fields: dict[str, Any]


@dataclass(frozen=True)
class Study:
    """A validated study (see the module docstring).

    Attributes
    ----------
    name, description : str
        Identifier and free text.
    population : Population
        Who.
    protocols : tuple of str
        Protocol names or files (resolved paths).
    controllers : tuple of ControllerSpec
        What controls them.
    plant, model : str
        The simulated leg, and the controller's model (``nominal``: the base participant; ``own``: the member's).
    seeds : tuple of int
        Seeds of the virtual leg (noise).
    metrics : tuple of str
        Metrics kept per row.
    tolerances : dict
        Metric name to the tolerance of the report's "fraction within".
    series_participants : tuple of int
        Members whose trials keep their time series.
    source : str
        Where it was read from.
    protocol_ids : tuple of str
        Per protocol, a hash of its file's text (what the trial keys use: not its path).
    trial_timeout_s : float
        Longest time one trial may run on a local worker [s] (a run setting: not part of the trials' keys).
    """

    name: str
    description: str
    population: Population
    protocols: tuple[str, ...]
    controllers: tuple[ControllerSpec, ...]
    plant: str
    model: str
    seeds: tuple[int, ...]
    metrics: tuple[str, ...]
    tolerances: dict[str, float]
    series_participants: tuple[int, ...] = field(default=())
    source: str = "<dict>"
    protocol_ids: tuple[str, ...] = ()
    trial_timeout_s: float = 1800.0

    def identity(self, trials: list[TrialSpec] | None = None) -> str:
        """A hash of the trials this study defines (its keys), recorded in its output folder.

        Parameters
        ----------
        trials : list of TrialSpec, optional
            :meth:`trials`, where the caller has them already.
        """
        return hashlib.sha256("".join(sorted(t.key for t in trials or self.trials())).encode()).hexdigest()[:16]

    def trials(self, series_dir: str | None = None) -> list[TrialSpec]:
        """The cross product of members, protocols, controllers and seeds, in that nesting order.

        Parameters
        ----------
        series_dir : str, optional
            Folder where the trials of :attr:`series_participants` save their time series.
        """
        out = []
        for member in self.population.sample():
            for proto, proto_id in zip(self.protocols, self.protocol_ids):
                for c in self.controllers:
                    for seed in self.seeds:
                        what = {
                            "population": self.population.definition,
                            "member": member.index,
                            "protocol": proto_id,
                            "controller": c.label,
                            "settings": c.settings,
                            "plant": self.plant,
                            "model": self.model,
                            "seed": seed,
                        }
                        key = hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:16]
                        series = (
                            os.path.join(series_dir, key)
                            if series_dir is not None and member.index in self.series_participants
                            else None
                        )
                        out.append(
                            TrialSpec(
                                key,
                                {
                                    "participant": member.index,
                                    "member": member.name,
                                    "base": member.base,
                                    "nominal": self.population.base,
                                    "values": dict(member.values),
                                    "protocol": proto,
                                    "controller": c.label,
                                    "settings": dict(c.settings),
                                    "plant": self.plant,
                                    "model": self.model,
                                    "seed": seed,
                                    "metrics": list(self.metrics),
                                    "series_dir": series,
                                },
                            )
                        )
        return out


def study_from_dict(data: dict[str, Any], source: str = "<dict>", root: Path | None = None) -> Study:
    """Validate a parsed study file.

    Parameters
    ----------
    data : dict
        The parsed TOML.
    source : str
        Where it came from (for messages).
    root : Path, optional
        Folder that relative paths (population, protocols) are relative to.
    """
    f = validated(_StudyFile, data, "study", source, StudyFileError)
    root = root or Path.cwd()
    if isinstance(f.population, dict):
        pop = population_from_dict(f.population, f"{source} [population]")
    else:
        path = (root / f.population) if not Path(f.population).is_absolute() else Path(f.population)
        if not path.is_file():
            raise StudyFileError(f"study {source}: field `population`: file {path} does not exist")
        pop = population_from_dict(read_toml(path, "population", StudyFileError), str(path))
    protocols, ids = [], []
    for i, p in enumerate(f.protocols):
        resolved = str((root / p).resolve()) if (p.endswith(".toml") and not Path(p).is_absolute()) else p
        try:
            proto = load_protocol(resolved)
        except InputError as err:
            raise StudyFileError(f"study {source}: field `protocols[{i}]`: {err}") from None
        if not hasattr(proto, "reference"):
            raise StudyFileError(
                f"study {source}: field `protocols[{i}]`: {p!r} is an identification test, not a controller protocol"
            )
        protocols.append(resolved)
        ids.append(_protocol_identity(proto.source))
    for i in f.output.series_participants:
        if not 0 <= i < pop.size:
            raise StudyFileError(
                f"study {source}: field `output.series_participants`: {i} is not a member (0 to {pop.size - 1})"
            )
    controllers = tuple(ControllerSpec(_label(c), c.settings()) for c in f.controller)
    if f.model == "nominal" and pop.base is None:
        raise StudyFileError(
            f"study {source}: field `model`: a degenerate population (participants = [...]) has "
            'no nominal participant; use model = "own"'
        )
    return Study(
        f.name,
        f.description,
        pop,
        tuple(protocols),
        controllers,
        f.plant,
        f.model,
        tuple(f.seeds),
        tuple(f.metrics or METRICS),
        dict(f.tolerances),
        tuple(f.output.series_participants),
        source,
        tuple(ids),
        f.trial_timeout_s,
    )


def _protocol_identity(source: str) -> str:
    """A hash of a protocol's file text (``built-in:NAME`` or a path)."""
    from importlib import resources

    if source.startswith("built-in:"):
        text = (resources.files("fesmpc.experiments") / "data" / f"{source[9:]}.toml").read_text()
    else:
        text = Path(source).read_text()
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def load_study(path: str | os.PathLike[str]) -> Study:
    """Read and validate a study file.

    Parameters
    ----------
    path : str or path
        The study file.
    """
    p = Path(path)
    return study_from_dict(read_toml(p, "study", StudyFileError), str(p), p.parent)


#: What ``fesmpc study --example`` prints: a small study (12 participants x 1 protocol x 3 controllers = 36 trials).
EXAMPLE = """# A small study: 12 virtual participants around P1, the chapter's NMPC at 2 and 5 iterations and the PID,
# on the regulation protocol. Run it with: fesmpc study example.toml --out example_study
name = "example"
description = "P1-like participants: NMPC (2 and 5 iterations) against PID on the regulation protocol"
protocols = ["regulation"]
plant = "virtual"
model = "nominal"
seeds = [0]

[population]
name = "p1-like"
base = "P1"
size = 12
seed = 1
[population.parameters]
Fmax = { dist = "normal", mean = 1161.4, sd = 120.0, low = 850.0, high = 1500.0 }
Ta = { dist = "lognormal", median = 0.16, sigma = 0.2 }
k1 = { dist = "uniform", low = 1.5, high = 6.0 }
theta_opt_deg = { dist = "normal", mean = 65.0, sd = 5.0 }
delay_s = { dist = "uniform", low = 0.0, high = 0.05 }
[population.correlations]
"Fmax,Ta" = 0.3

[[controller]]
kind = "nmpc"
iterations = 2

[[controller]]
kind = "nmpc"
iterations = 5

[[controller]]
kind = "pid"

[tolerances]
ssrms_max_deg = 2.0

[output]
series_participants = [0]
"""
