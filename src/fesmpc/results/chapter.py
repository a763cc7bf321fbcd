"""The chapter's published results (Tables 4.1-4.3, the fatigue comparison, the computation time)."""

from __future__ import annotations

__all__ = ["CHAPTER"]

#: Chapter 4's numbers, by protocol. Lists follow the protocol's window order; one entry per participant.
CHAPTER: dict = {
    "regulation": {  # Table 4.1 (experiments)
        "transient_rms_deg": {"P1": [14.4], "P2": [13.5], "P3": [13.4]},
        "ssrms_deg": {"P1": [0.841], "P2": [1.45], "P3": [1.71]},
    },
    "steps": {  # Table 4.2 (experiments): windows 5-10/15-20/25-30 s and 10-15/20-25/30-35 s
        "transient_rms_deg": {"P1": [15.0, 10.8, 15.0], "P2": [13.0, 8.40, 12.7], "P3": [13.6, 6.72, 13.6]},
        "ssrms_deg": {"P1": [1.15, 2.34, 3.44], "P2": [0.920, 1.89, 2.51], "P3": [1.00, 2.70, 1.38]},
    },
    "disturbance": {  # Table 4.3 (experiments)
        "transient_rms_deg": {"P1": [17.07], "P2": [13.2], "P3": [13.9]},
        "ssrms_deg": {"P1": [1.12], "P2": [1.03], "P3": [2.05]},
    },
    "fatigue": {  # Fig. 4.5, one participant
        "nmpc": {"peak_torque_Nm": 69.6, "ssrms_deg": [6.17], "rms_current_mA": 51.0, "ntt_s": 19.1},
        "pid": {"peak_torque_Nm": 73.9, "ssrms_deg": [3.70], "rms_current_mA": 55.0, "ntt_s": 14.2},
    },
    "computation_time_ms": 2.0,  # average NMPC time per step
}
