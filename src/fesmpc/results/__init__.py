"""Trial results: the time series a session records, the chapter's metrics computed from it, and the trial's
files. Data and arithmetic only (numpy): no controller, plant or plotting code, so every layer above can use it.
"""

from .metrics import compute_metrics, ntt_integral_s, peak_torque_Nm, rms_current_mA, rms_error_deg, step_time_stats_us
from .series import COLUMNS, TimeSeries
from .trial import Metrics, OutputFolderError, TrialResult, check_output_dir, prepare_output_dir

__all__ = [
    "TimeSeries",
    "COLUMNS",
    "Metrics",
    "TrialResult",
    "OutputFolderError",
    "prepare_output_dir",
    "check_output_dir",
    "compute_metrics",
    "rms_error_deg",
    "rms_current_mA",
    "ntt_integral_s",
    "peak_torque_Nm",
    "step_time_stats_us",
]
