"""Beyond the chapter: the chapter's NMPC, the offset-free NMPC, the fatigue-aware NMPC and the PID on the four
protocols and every participant, on the virtual participant over several seeds, and the fatigue protocol's
trade-off between tracking and fatigue as the fatigue weight varies (``fesmpc reproduce --observers``)."""

from __future__ import annotations

import itertools
import multiprocessing
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from tqdm import tqdm

from ..errors import InputError
from ..results import TrialResult

__all__ = ["ComparisonConfig", "ComparisonData", "CONTENDERS", "run_comparison", "pooled"]

#: The controllers compared: (label, controller, observer). The fatigue-aware NMPC runs with weight 0 here
#: (it tracks, knowing the fitness); its weight is varied in the trade-off.
CONTENDERS: tuple[tuple[str, str, str], ...] = (
    ("chapter NMPC", "nmpc", "none"),
    ("offset-free NMPC", "nmpc", "offset"),
    ("fatigue-aware NMPC", "nmpc", "fatigue"),
    ("PID", "pid", "none"),
)


@dataclass(frozen=True)
class ComparisonConfig:
    """What the comparison runs.

    Attributes
    ----------
    participants : tuple of str
        Participants (built-in names or files).
    protocols : tuple of str
        Protocols (built-in names or files).
    seeds : tuple of int
        Seeds of the virtual participant.
    fatigue_weights : tuple of float
        Weights of the fatigue-aware NMPC on the fatigue protocol's trade-off curve [J per unit of fitness].
    tradeoff_seeds : tuple of int
        Seeds of the trade-off curve (its points are the medians over them).
    iterations : int
        NMPC gradient iterations per step.
    jobs : int
        Worker processes (1: in this process).
    example_participant : str
        Whose trials (seed ``seeds[0]``) the time-series figures show.
    """

    participants: tuple[str, ...] = ("P1", "P2", "P3")
    protocols: tuple[str, ...] = ("regulation", "steps", "disturbance", "fatigue")
    seeds: tuple[int, ...] = tuple(range(10))
    fatigue_weights: tuple[float, ...] = (0.0, 10.0, 30.0, 100.0, 300.0, 1000.0)
    tradeoff_seeds: tuple[int, ...] = (0, 1, 2)
    iterations: int = 5
    jobs: int = 2
    example_participant: str = "P2"

    def __post_init__(self) -> None:
        if not self.seeds or not self.participants or not self.protocols:
            raise InputError("the comparison needs at least one participant, protocol and seed")
        if not isinstance(self.jobs, int) or self.jobs < 1:
            raise InputError(f"`jobs` must be an integer >= 1, got {self.jobs!r}")
        if any(not (w >= 0) for w in self.fatigue_weights):
            raise InputError(f"fatigue weights must be >= 0, got {self.fatigue_weights}")


@dataclass
class ComparisonData:
    """The comparison's trials, as plain rows (one per trial) and a few example results.

    Attributes
    ----------
    rows : list of dict
        ``protocol``, ``participant``, ``seed``, ``label``, ``ssrms_deg`` (per window), ``transient_rms_deg``,
        ``rms_current_mA``, ``ntt_s`` (fatigue protocol) of every contender's trial.
    tradeoff : list of dict
        The same for the fatigue protocol's trade-off: ``label`` is ``"fatigue-aware NMPC"`` with
        ``fatigue_weight``, or the chapter's NMPC / PID as points.
    examples : dict
        ``(protocol, label)`` to the :class:`TrialResult` of the example participant's first seed.
    config : ComparisonConfig
        What was run.
    """

    rows: list[dict[str, Any]] = field(default_factory=list)
    tradeoff: list[dict[str, Any]] = field(default_factory=list)
    examples: dict[tuple[str, str], TrialResult] = field(default_factory=dict)
    config: ComparisonConfig = field(default_factory=ComparisonConfig)


def _trial(job: dict[str, Any]) -> tuple[dict[str, Any], TrialResult | None]:
    from ..experiments.run import run_protocol

    res = run_protocol(
        job["protocol"],
        job["participant"],
        plant="virtual",
        controller=job["controller"],
        observer=job["observer"],
        fatigue_weight=job.get("fatigue_weight"),
        seed=job["seed"],
        iterations=job["iterations"],
    )
    m = res.metrics
    row = {k: job[k] for k in ("protocol", "participant", "seed", "label", "kind")}
    row.update(
        protocol_name=res.metadata["protocol"],
        participant_name=res.metadata["participant"],
        fatigue_weight=job.get("fatigue_weight"),
        ssrms_deg=list(m.ssrms_deg),
        transient_rms_deg=list(m.transient_rms_deg),
        rms_current_mA=m.rms_current_mA,
        ntt_s=m.ntt_s,
    )
    return row, (res if job["keep"] else None)


def _jobs(cfg: ComparisonConfig) -> list[dict[str, Any]]:
    jobs = []
    for proto, part, seed, (label, ctrl, obs) in itertools.product(
        cfg.protocols, cfg.participants, cfg.seeds, CONTENDERS
    ):
        jobs.append(
            {
                "protocol": proto,
                "participant": part,
                "seed": seed,
                "label": label,
                "controller": ctrl,
                "observer": obs,
                "iterations": cfg.iterations,
                "kind": "contender",
                "keep": part == cfg.example_participant and seed == cfg.seeds[0],
            }
        )
    if "fatigue" in cfg.protocols:
        for part, seed in itertools.product(cfg.participants, cfg.tradeoff_seeds):
            for w in cfg.fatigue_weights:
                jobs.append(
                    {
                        "protocol": "fatigue",
                        "participant": part,
                        "seed": seed,
                        "label": "fatigue-aware NMPC",
                        "controller": "nmpc",
                        "observer": "fatigue",
                        "fatigue_weight": float(w),
                        "iterations": cfg.iterations,
                        "kind": "tradeoff",
                        "keep": False,
                    }
                )
            for label, ctrl, obs in (CONTENDERS[0], CONTENDERS[3]):
                jobs.append(
                    {
                        "protocol": "fatigue",
                        "participant": part,
                        "seed": seed,
                        "label": label,
                        "controller": ctrl,
                        "observer": obs,
                        "iterations": cfg.iterations,
                        "kind": "tradeoff",
                        "keep": False,
                    }
                )
    return jobs


def pooled(
    fn: Callable[[dict[str, Any]], tuple[dict[str, Any], TrialResult | None]], jobs: Sequence[dict[str, Any]], n: int
) -> Iterator[tuple[dict[str, Any], TrialResult | None]]:
    """``fn`` of each job, in order: in this process (``n == 1``) or in ``n`` spawned worker processes.

    Parameters
    ----------
    fn : callable
        A module-level function (picklable), a job's ``(row, result or None)``.
    jobs : sequence of dict
        The jobs.
    n : int
        Worker processes.
    """
    if n == 1:
        yield from map(fn, jobs)
        return
    with ProcessPoolExecutor(n, mp_context=multiprocessing.get_context("spawn")) as pool:
        yield from pool.map(fn, jobs, chunksize=4)


def run_comparison(cfg: ComparisonConfig = ComparisonConfig(), *, progress: bool = True) -> ComparisonData:
    """Run the comparison's trials (in ``cfg.jobs`` processes).

    Parameters
    ----------
    cfg : ComparisonConfig
        What to run.
    progress : bool
        Show a progress bar.

    Returns
    -------
    ComparisonData
        The rows, the trade-off and the examples.
    """
    jobs = _jobs(cfg)
    data = ComparisonData(config=cfg)
    for row, res in tqdm(
        pooled(_trial, jobs, cfg.jobs), total=len(jobs), desc="observer comparison", unit="trial", disable=not progress
    ):
        (data.rows if row["kind"] == "contender" else data.tradeoff).append(row)
        if res is not None:
            data.examples[(row["protocol_name"], row["label"])] = res
    return data
