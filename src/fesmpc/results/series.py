"""The time series a session records: one row per control sample, SI units inside, units in the CSV's
column names.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError

__all__ = ["TimeSeries", "COLUMNS", "FIELDS", "MOTOR_FIELDS"]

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
    ("d_est", "d_est_Nm", 1.0),
    ("mu_est", "mu_est", 1.0),
    ("current_req_mA", "current_req_mA", 1.0),
    ("motor_cmd_Nm", "motor_cmd_Nm", 1.0),
    ("motor_Nm", "motor_Nm", 1.0),
)
#: The knee motor's columns: NaN in a session without a motor, and then left out of its CSV and its log, which
#: stay what they were before the motor existed (a file without them reads back as NaN).
MOTOR_FIELDS: tuple[str, ...] = ("motor_cmd_Nm", "motor_Nm")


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
    current_mA : stimulation current delivered [mA]: what the stimulator acknowledged (rounded down to its
        step; a command it never received does not count), what a network rig reported applying, or on the
        simulated leg the current requested (no device in between)
    current_req_mA : current the command requested through the participant's conversion
        ``I_thr + u (I_sat - I_thr)`` [mA] (0 for ``u = 0``), before any device's rounding
    torque : load-cell torque [N m]
    step_time : time spent in the controller's step [s]
    cost : NMPC cost J of the step (NaN for other controllers)
    iterations : solver iterations of the step
    lateness : how late the sample started after its deadline [s] (0 when not paced in real time)
    latency : time from reading the sensors to sending the stimulation [s]
    d_est : the observer's torque-offset estimate [N m] (NaN without an offset or fatigue observer)
    mu_est : the fatigue observer's fitness estimate [-] (NaN without one)
    motor_cmd_Nm : the controller's knee-motor torque command [N m], positive extends (NaN without a motor, or
        where the controller did not run)
    motor_Nm : the motor torque sent after the supervisor's motor guard [N m] (NaN without a motor)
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
    lateness: np.ndarray = None  # type: ignore[assignment]  # None: NaN, filled in by __post_init__
    latency: np.ndarray = None  # type: ignore[assignment]  # None: NaN, filled in by __post_init__
    d_est: np.ndarray = None  # type: ignore[assignment]  # None: NaN, filled in by __post_init__
    mu_est: np.ndarray = None  # type: ignore[assignment]  # None: NaN, filled in by __post_init__
    current_req_mA: np.ndarray = None  # type: ignore[assignment]  # None: NaN, filled in by __post_init__
    motor_cmd_Nm: np.ndarray = None  # type: ignore[assignment]  # None: NaN, filled in by __post_init__
    motor_Nm: np.ndarray = None  # type: ignore[assignment]  # None: NaN, filled in by __post_init__

    def __post_init__(self) -> None:
        n = len(self.t)
        for f in fields(self):
            value = getattr(self, f.name)
            a = np.full(n, np.nan) if value is None else np.asarray(value, dtype=float)
            if a.shape != (n,):
                raise InputError(f"TimeSeries.{f.name} must have shape ({n},), got {a.shape}")
            object.__setattr__(self, f.name, a)

    def __len__(self) -> int:
        return len(self.t)

    @classmethod
    def empty(cls) -> TimeSeries:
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

    @property
    def has_motor(self) -> bool:
        """Whether the session drove a knee motor (its motor columns hold numbers)."""
        return bool(np.any(np.isfinite(self.motor_Nm)))

    def write_csv(self, path: Path) -> None:
        """Write the columns to ``path`` (CSV, header with units; the motor's only where there was one)."""
        cols = self.to_columns()
        if not self.has_motor:
            cols = {c: v for c, v in cols.items() if c not in MOTOR_FIELDS}
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(list(cols))
            for row in zip(*cols.values()):
                w.writerow([f"{v:.10g}" for v in row])

    @classmethod
    def read_csv(cls, path: Path) -> TimeSeries:
        """Read a CSV written by :meth:`write_csv`."""
        with open(path, newline="") as fh:
            rows = list(csv.reader(fh))
        header, data = rows[0], np.array(rows[1:], dtype=float).reshape(-1, len(rows[0]))
        by_col = {c: data[:, i] for i, c in enumerate(header)}
        return cls(**{name: by_col[col] / scale for name, col, scale in COLUMNS if col in by_col})


#: The :class:`TimeSeries` field names, in order (a session records its rows by these names).
FIELDS: tuple[str, ...] = tuple(f.name for f in fields(TimeSeries))
