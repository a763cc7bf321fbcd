"""Trial results: the time series a session records, its metadata and metrics; saving and loading them.

Data only (no controller code), so that :mod:`fesmpc.analysis` can use it. Angles in radians inside; the
saved CSV has the unit in every column name.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["TimeSeries", "Metrics", "TrialResult", "OutputFolderError", "prepare_output_dir", "COLUMNS"]

#: Time-series fields, their CSV column names (with units) and conversions from SI.
COLUMNS: tuple[tuple[str, str, float], ...] = (
    ("t", "t_s", 1.0),
    ("theta", "theta_meas_deg", 180 / math.pi),
    ("theta_true", "theta_true_deg", 180 / math.pi),
    ("theta_ref", "theta_ref_deg", 180 / math.pi),
    ("omega_est", "omega_est_deg_per_s", 180 / math.pi),
    ("a_est", "a_est", 1.0),
    ("a_true", "a_true", 1.0),
    ("mu_true", "mu_true", 1.0),
    ("u_cmd", "u_cmd", 1.0),
    ("u", "u_applied", 1.0),
    ("current_mA", "current_mA", 1.0),
    ("torque", "torque_Nm", 1.0),
    ("step_time", "step_time_us", 1e6),
    ("cost", "nmpc_cost_J", 1.0),
    ("iterations", "iterations", 1.0),
    ("lateness", "lateness_us", 1e6),
    ("latency", "read_to_write_us", 1e6),
)


class OutputFolderError(ValueError):
    """The output folder exists and is not empty (never overwritten silently)."""


def prepare_output_dir(path: str | Path, *, overwrite: bool = False) -> Path:
    """Create ``path``; refuse an existing non-empty folder unless ``overwrite``."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputFolderError(f"output path {p} exists and is not a folder")
    if p.is_dir() and any(p.iterdir()) and not overwrite:
        raise OutputFolderError(f"output folder {p} exists and is not empty; choose another or pass --overwrite")
    p.mkdir(parents=True, exist_ok=True)
    return p


@dataclass(frozen=True)
class TimeSeries:
    """Samples of one phase of a session, one row per control sample ``k`` (all arrays shape (K,)).

    Attributes
    ----------
    t : time of the sample [s]
    theta : measured knee angle [rad]
    theta_true : true angle of the simulated leg [rad] (NaN on a real rig)
    theta_ref : reference angle [rad] (NaN where regulation is off)
    omega_est, a_est : estimated velocity [rad/s] and activation [-]
    a_true, mu_true : true activation and fitness of the simulated leg [-] (NaN on a rig)
    u_cmd : controller output [-]; u : stimulation applied after the safety supervisor [-]
    current_mA : stimulation current applied [mA]
    torque : load-cell torque [N m]
    step_time : time spent in the controller's step [s]
    cost : NMPC cost J of the step (NaN for other controllers)
    iterations : solver iterations of the step
    lateness : how late the sample started after its deadline [s] (0 when not paced in real time)
    latency : time from reading the sensors to sending the stimulation [s]
    """

    t: np.ndarray
    theta: np.ndarray
    theta_true: np.ndarray
    theta_ref: np.ndarray
    omega_est: np.ndarray
    a_est: np.ndarray
    a_true: np.ndarray
    mu_true: np.ndarray
    u_cmd: np.ndarray
    u: np.ndarray
    current_mA: np.ndarray
    torque: np.ndarray
    step_time: np.ndarray
    cost: np.ndarray
    iterations: np.ndarray
    lateness: np.ndarray | None = None
    latency: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.t)
        for f in fields(self):
            value = getattr(self, f.name)
            a = np.full(n, np.nan) if value is None else np.asarray(value, dtype=float)
            if a.shape != (n,):
                raise ValueError(f"TimeSeries.{f.name} must have shape ({n},), got {a.shape}")
            object.__setattr__(self, f.name, a)

    def __len__(self) -> int:
        return len(self.t)

    @classmethod
    def empty(cls) -> "TimeSeries":
        """A series with no samples."""
        return cls(**{f.name: np.zeros(0) for f in fields(cls)})

    def window(self, t0: float, t1: float) -> np.ndarray:
        """Boolean mask of the samples with ``t0 <= t < t1``."""
        return (self.t >= t0 - 1e-9) & (self.t < t1 - 1e-9)

    def to_columns(self) -> dict[str, np.ndarray]:
        """Columns with units in their names (degrees for angles, microseconds for step times)."""
        return {col: getattr(self, name) * scale for name, col, scale in COLUMNS}

    def to_dataframe(self) -> Any:
        """The series as a pandas DataFrame (needs pandas)."""
        try:
            import pandas as pd
        except ImportError as err:  # pragma: no cover - depends on the environment
            raise ImportError("to_dataframe() needs pandas: pip install pandas") from err
        return pd.DataFrame(self.to_columns())

    def write_csv(self, path: Path) -> None:
        """Write the columns to ``path`` (CSV, header with units)."""
        cols = self.to_columns()
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(list(cols))
            for row in zip(*cols.values()):
                w.writerow([f"{v:.10g}" for v in row])

    @classmethod
    def read_csv(cls, path: Path) -> "TimeSeries":
        """Read a CSV written by :meth:`write_csv`."""
        with open(path, newline="") as fh:
            rows = list(csv.reader(fh))
        header, data = rows[0], np.array(rows[1:], dtype=float).reshape(-1, len(rows[0]))
        by_col = {c: data[:, i] for i, c in enumerate(header)}
        return cls(**{name: by_col[col] / scale for name, col, scale in COLUMNS if col in by_col})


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
    """

    transient_rms_deg: list[float]
    ssrms_deg: list[float]
    rms_current_mA: float
    step_time_us: dict[str, float]
    ntt_s: float | None = None
    peak_torque_Nm: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (the keys of ``fesmpc run --json``)."""
        d = asdict(self)
        if d["ntt_s"] is None:
            d.pop("ntt_s")
        if d["peak_torque_Nm"] is None:
            d.pop("peak_torque_Nm")
        return d


@dataclass(frozen=True)
class TrialResult:
    """Everything one trial produced.

    Attributes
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

    def plot(self, ax: Any = None, *, label: str | None = None) -> Any:
        """Figure in the style of the chapter (angle and reference, stimulation, activation)."""
        from .analysis.figures import plot_trial

        return plot_trial(self, ax=ax, label=label)

    def save(self, folder: str | Path, *, overwrite: bool = False) -> Path:
        """Write ``timeseries.csv`` (and isometric CSVs), ``metadata.json``, ``summary.json``, ``events.json``."""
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
    def load(cls, folder: str | Path) -> "TrialResult":
        """Read a folder written by :meth:`save`."""
        p = Path(folder)
        m = json.loads((p / "summary.json").read_text())
        metrics = Metrics(**{k: m.get(k) for k in (f.name for f in fields(Metrics))})
        pre = TimeSeries.read_csv(p / "isometric_pre.csv") if (p / "isometric_pre.csv").exists() else None
        post = TimeSeries.read_csv(p / "isometric_post.csv") if (p / "isometric_post.csv").exists() else None
        events = json.loads((p / "events.json").read_text()) if (p / "events.json").exists() else []
        return cls(TimeSeries.read_csv(p / "timeseries.csv"), metrics, json.loads((p / "metadata.json").read_text()),
                   pre, post, events)
