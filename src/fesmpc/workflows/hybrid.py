"""The hybrid machine's comparison (``fesmpc reproduce --hybrid``): stimulation alone, fatigue-based switching
with a PID and with an NMPC on the active actuator, and the hybrid NMPC, on protocol ``hybrid`` for every
participant on the exact and the virtual plants; and the hybrid NMPC's motor weight swept into a trade-off
curve between the muscle's fitness at the end and the motor's effort, with the switching controllers as
points beside it."""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm import tqdm

from ..errors import InputError
from ..results import TrialResult
from .compare import pooled

__all__ = [
    "HybridConfig",
    "HybridData",
    "HYBRID_CONTENDERS",
    "run_hybrid",
    "max_steady_deviation_deg",
]

#: The controllers compared: (label, controller).
HYBRID_CONTENDERS: tuple[tuple[str, str], ...] = (
    ("NMPC, stimulation alone", "nmpc"),
    ("switching, PID", "switching-pid"),
    ("switching, NMPC", "switching-nmpc"),
    ("hybrid NMPC", "hybrid-nmpc"),
)


@dataclass(frozen=True)
class HybridConfig:
    """What the hybrid comparison runs.

    Attributes
    ----------
    participants : tuple of str
        Participants (built-in names or files with a ``[motor]`` table, or the default motor).
    plants : tuple of str
        ``exact`` and/or ``virtual``.
    motor_weights : tuple of float
        The hybrid NMPC's motor weights of the trade-off curve (exact plant) [-], each > 0.
    iterations : int
        NMPC gradient iterations per step.
    seed : int
        Seed of the virtual participants.
    jobs : int
        Worker processes (1: in this process).
    example_participant : str
        Whose exact-plant trials the time-series figure shows.
    """

    participants: tuple[str, ...] = ("P1", "P2", "P3")
    plants: tuple[str, ...] = ("exact", "virtual")
    motor_weights: tuple[float, ...] = (0.1, 0.3, 0.5, 0.7, 1.0, 1.5, 2.0, 5.0, 100.0)
    iterations: int = 5
    seed: int = 0
    jobs: int = 2
    example_participant: str = "P1"

    def __post_init__(self) -> None:
        if not self.participants or not self.plants:
            raise InputError("the hybrid comparison needs at least one participant and one plant")
        if not isinstance(self.jobs, int) or self.jobs < 1:
            raise InputError(f"`jobs` must be an integer >= 1, got {self.jobs!r}")
        if any(not (math.isfinite(w) and w > 0) for w in self.motor_weights):
            raise InputError(f"`motor_weights` must be finite numbers > 0, got {self.motor_weights}")


@dataclass
class HybridData:
    """The comparison's trials as plain rows, the trade-off rows, and the example trials.

    Attributes
    ----------
    rows : list of dict
        One per (participant, plant, controller): ``label``, ``controller``, ``participant``, ``plant``,
        ``worst_ssrms_deg``, ``max_dev_deg`` (the largest error in the steady windows), the hybrid metrics,
        ``mean_fitness`` and ``min_fitness`` (the leg's fitness over the regulation).
    tradeoff : list of dict
        The hybrid NMPC per motor weight (exact plant), and the switching controllers, as rows.
    examples : dict
        ``label -> TrialResult`` of the example participant on the exact plant.
    config : HybridConfig
        What ran.
    """

    config: HybridConfig
    rows: list[dict[str, Any]] = field(default_factory=list)
    tradeoff: list[dict[str, Any]] = field(default_factory=list)
    examples: dict[str, TrialResult] = field(default_factory=dict)


def max_steady_deviation_deg(result: TrialResult) -> float:
    """The largest ``|theta - theta_ref|`` [deg] within the protocol's steady windows.

    Parameters
    ----------
    result : TrialResult
        A closed-loop trial with its windows in its metadata.
    """
    s = result.series
    mask = np.zeros(len(s.t), dtype=bool)
    for a, b in result.metadata["windows"]["steady"]:
        mask |= (s.t >= a) & (s.t < b)
    err = np.abs(np.degrees(s.theta[mask] - s.theta_ref[mask]))
    return float(np.max(err)) if err.size else math.nan


_HYBRID_FIELDS = ("rms_current_mA", "motor_rms_Nm", "motor_energy_J", "handovers", "max_handover_dev_deg")
_MORE_FIELDS = ("time_on_fes_s", "final_fitness")


def _trial(job: Mapping[str, Any]) -> tuple[dict[str, Any], TrialResult | None]:
    from ..experiments.run import run_protocol

    kw = {} if job["motor_weight"] is None else {"motor_weight": job["motor_weight"]}
    res = run_protocol(
        "hybrid",
        job["participant"],
        plant=job["plant"],
        controller=job["controller"],
        iterations=job["iterations"],
        seed=job["seed"],
        **kw,
    )
    m = res.metrics
    row = {k: job[k] for k in ("participant", "plant", "label", "controller", "motor_weight", "kind")}
    row["participant_name"] = res.metadata["participant"]
    row["worst_ssrms_deg"] = float(np.nanmax(m.ssrms_deg))
    row["max_dev_deg"] = max_steady_deviation_deg(res)
    mu = res.series.mu_true[res.series.t >= res.metadata["windows"]["transient"][0][0]]
    row["mean_fitness"], row["min_fitness"] = float(np.mean(mu)), float(np.min(mu))  # over the regulation
    for f in _HYBRID_FIELDS + _MORE_FIELDS:
        v = getattr(m, f)
        row[f] = None if v is None or (isinstance(v, float) and not math.isfinite(v)) else v
    return row, (res if job["keep"] else None)


def _jobs(cfg: HybridConfig) -> list[dict[str, Any]]:
    base = {"iterations": cfg.iterations, "seed": cfg.seed, "motor_weight": None}
    jobs = [
        base
        | {
            "participant": part,
            "plant": plant,
            "label": label,
            "controller": ctrl,
            "kind": "trial",
            "keep": plant == "exact" and part == cfg.example_participant,
        }
        for part, plant, (label, ctrl) in itertools.product(cfg.participants, cfg.plants, HYBRID_CONTENDERS)
    ]
    for part, w in itertools.product(cfg.participants, cfg.motor_weights):
        jobs.append(
            base
            | {
                "participant": part,
                "plant": "exact",
                "label": "hybrid NMPC",
                "controller": "hybrid-nmpc",
                "motor_weight": float(w),
                "kind": "tradeoff",
                "keep": False,
            }
        )
    return jobs


def run_hybrid(cfg: HybridConfig = HybridConfig(), *, progress: bool = True) -> HybridData:
    """Run the hybrid comparison's trials (in ``cfg.jobs`` processes).

    Parameters
    ----------
    cfg : HybridConfig
        What to run.
    progress : bool
        Show a progress bar.

    Returns
    -------
    HybridData
        The rows, the trade-off and the examples.
    """
    jobs = _jobs(cfg)
    data = HybridData(config=cfg)
    for row, res in tqdm(
        pooled(_trial, jobs, cfg.jobs), total=len(jobs), desc="hybrid", unit="trial", disable=not progress
    ):
        if row["kind"] == "trial":
            data.rows.append(row)
            if row["plant"] == "exact" and row["controller"] in ("switching-pid", "switching-nmpc"):
                data.tradeoff.append(row)
        else:
            data.tradeoff.append(row)
        if res is not None:
            data.examples[row["label"]] = res
    return data
