"""Trial results: a trial's time series, metadata, metrics and events; saving and loading their folder."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from ..errors import InputError
from .series import TimeSeries

__all__ = ["Metrics", "TrialResult", "OutputFolderError", "prepare_output_dir"]


class OutputFolderError(InputError):
    """The output folder exists and is not empty (never overwritten silently)."""


def check_output_dir(path: str | Path, *, overwrite: bool = False) -> Path:
    """Refuse ``path`` as an output folder if it is a file, or a non-empty folder unless ``overwrite``;
    creates nothing (so that a run checks its folder before it asks anyone anything).

    Parameters
    ----------
    path : str or Path
        The folder.
    overwrite : bool
        Allow a non-empty folder.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputFolderError(f"output path {p} exists and is not a folder")
    if p.is_dir() and any(p.iterdir()) and not overwrite:
        raise OutputFolderError(f"output folder {p} exists and is not empty; choose another or pass --overwrite")
    return p


def prepare_output_dir(path: str | Path, *, overwrite: bool = False) -> Path:
    """Create ``path`` after :func:`check_output_dir`.

    Parameters
    ----------
    path : str or Path
        The folder.
    overwrite : bool
        Allow a non-empty folder.
    """
    p = check_output_dir(path, overwrite=overwrite)
    p.mkdir(parents=True, exist_ok=True)
    return p


@dataclass(frozen=True)
class Metrics:
    """The chapter's metrics of one trial.

    Attributes
    ----------
    transient_rms_deg : list of float
        RMS angle error in each transient window, in the protocol's order [deg].
    ssrms_deg : list of float
        Steady-state RMS angle error in each steady window [deg].
    rms_current_mA : float
        RMS stimulation current over the protocol's current window [mA].
    step_time_us : dict
        Controller time per step: ``mean``, ``median``, ``p99``, ``max`` [us].
    ntt_s : float or None
        Normalised torque-time integral of the post-regulation isometric test [s] (fatigue protocol).
    peak_torque_Nm : float or None
        Peak torque of the pre-regulation isometric test [N m] (fatigue protocol).
    motor_rms_Nm, motor_energy_J : float or None
        The hybrid machine's knee motor: RMS torque over the current window [N m], and the mechanical work it
        did or absorbed, ``sum |tau omega| dt`` over the regulation [J] (None without a motor).
    handovers : int or None
        Hand-overs between the muscle and the motor (fatigue-based switching; None without a switcher).
    max_handover_dev_deg : float or None
        Largest angle error within 2 s of any hand-over [deg] (NaN: none happened).
    time_on_fes_s : float or None
        Regulation time with the muscle the active actuator [s].
    final_fitness : float or None
        The muscle's fitness at the end [-] (the simulated leg's; on a rig, the observer's estimate).
    """

    transient_rms_deg: list[float]
    ssrms_deg: list[float]
    rms_current_mA: float
    step_time_us: dict[str, float]
    ntt_s: float | None = None
    peak_torque_Nm: float | None = None
    motor_rms_Nm: float | None = None
    motor_energy_J: float | None = None
    handovers: int | None = None
    max_handover_dev_deg: float | None = None
    time_on_fes_s: float | None = None
    final_fitness: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (the keys of ``fesmpc run --json``; a protocol's own metrics only where it has them)."""
        return {k: v for k, v in asdict(self).items() if v is not None}


@dataclass(frozen=True)
class TrialResult:
    """Everything one trial produced.

    Parameters
    ----------
    series : TimeSeries
        The regulation phase.
    metrics : Metrics
        The chapter's metrics.
    metadata : dict
        Participant, protocol, plant, controller settings, seed, versions.
    isometric_pre, isometric_post : TimeSeries or None
        Isometric tests around the regulation (fatigue protocol).
    events : list of dict
        Interventions of the safety supervisor and other events (``t``, ``kind``, ``detail``).
    """

    series: TimeSeries
    metrics: Metrics
    metadata: dict[str, Any]
    isometric_pre: TimeSeries | None = None
    isometric_post: TimeSeries | None = None
    events: list[dict[str, Any]] = field(default_factory=list)

    def to_dataframe(self) -> Any:
        """The regulation time series as a pandas DataFrame."""
        return self.series.to_dataframe()

    def save(self, folder: str | Path, *, overwrite: bool = False) -> Path:
        """Write ``timeseries.csv`` (and isometric CSVs), ``metadata.json``, ``summary.json``, ``events.json``.

        Parameters
        ----------
        folder : str or Path
            The result folder; created (with its parents) if missing.
        overwrite : bool, default False
            Write into a folder that is not empty (its files of the same names are replaced). Without it, a
            non-empty folder raises ``OutputFolderError``.

        Returns
        -------
        Path
            The folder.
        """
        out = prepare_output_dir(folder, overwrite=overwrite)
        self.series.write_csv(out / "timeseries.csv")
        if self.isometric_pre is not None:
            self.isometric_pre.write_csv(out / "isometric_pre.csv")
        if self.isometric_post is not None:
            self.isometric_post.write_csv(out / "isometric_post.csv")
        (out / "metadata.json").write_text(json.dumps(self.metadata, indent=2, default=str))
        (out / "summary.json").write_text(json.dumps(self.metrics.to_dict(), indent=2))
        (out / "events.json").write_text(json.dumps(self.events, indent=2, default=str))
        return out

    @classmethod
    def load(cls, folder: str | Path) -> TrialResult:
        """Read a folder written by :meth:`save`.

        Parameters
        ----------
        folder : str or Path
            The result folder (the isometric tests and the events are optional files in it).
        """
        p = Path(folder)
        m = json.loads((p / "summary.json").read_text())
        metrics = Metrics(**{k: m.get(k) for k in (f.name for f in fields(Metrics))})
        pre = TimeSeries.read_csv(p / "isometric_pre.csv") if (p / "isometric_pre.csv").exists() else None
        post = TimeSeries.read_csv(p / "isometric_post.csv") if (p / "isometric_post.csv").exists() else None
        events = json.loads((p / "events.json").read_text()) if (p / "events.json").exists() else []
        return cls(
            TimeSeries.read_csv(p / "timeseries.csv"),
            metrics,
            json.loads((p / "metadata.json").read_text()),
            pre,
            post,
            events,
        )
