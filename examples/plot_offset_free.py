"""
Offset-free NMPC under model mismatch
=====================================

The chapter's NMPC has no integral action: when its model is wrong, the steady-state error is the model's
static mismatch. The offset-free NMPC (``observer="offset"``) adds an extended Kalman filter that estimates
a constant torque offset on the knee from the measured angle; every sample the controller's model takes
the estimate and recomputes the steady-state target under it, so the offset is removed. Two cases of
mismatch: the virtual participant (seeded parameter errors and delay) on the ``steps`` protocol, and a
controller built for P1 regulating P2's leg.
"""

# %%
# Run both controllers on both cases
# ----------------------------------
# ``observer`` is a field of :class:`fesmpc.RunConfig` (``none`` is the chapter's estimator). With
# ``plant_participant`` the simulated leg follows another participant than the controller's model; the
# controller's current reaches it through that leg's own threshold and saturation.
import matplotlib.pyplot as plt
import numpy as np

import fesmpc

cases = {
    "virtual participant P1, steps": dict(protocol="steps", participant="P1", plant="virtual", seed=0),
    "P1's controller on P2's leg, regulation": dict(
        protocol="regulation", participant="P1", plant="exact", plant_participant="P2"
    ),
}
observers = {"chapter's NMPC": "none", "offset-free NMPC": "offset"}
results = {
    (case, label): fesmpc.run(fesmpc.RunConfig(**cfg, controller="nmpc", iterations=5, observer=obs))
    for case, cfg in cases.items()
    for label, obs in observers.items()
}

# %%
# Angles against the reference
# ----------------------------
# Top row: the knee angle [deg] and the reference (dashed). Bottom row: the offset-free NMPC's estimate of
# the torque offset ``d_est`` [N m] (positive toward flexion), recorded in the time series. Look at the
# steady parts: the chapter's NMPC settles beside the reference (by up to about 2 deg on the virtual
# participant and 9 deg on P2's leg), the offset-free one on it, once its estimate has converged.
fig, axes = plt.subplots(
    2, 2, sharex="col", figsize=(10.0, 6.0), layout="constrained", gridspec_kw={"height_ratios": [2, 1]}
)
for col, case in enumerate(cases):
    ax_angle, ax_d = axes[0, col], axes[1, col]
    for i, label in enumerate(observers):
        s = results[case, label].series
        ax_angle.plot(s.t, np.degrees(s.theta), color=f"C{i}", label=label)
    ax_angle.plot(s.t, np.degrees(s.theta_ref), "k--", lw=1, label="reference")
    ax_d.plot(s.t, s.d_est, color="C1")
    ax_angle.set(title=case, ylabel="knee angle [deg]")
    ax_d.set(xlabel="time [s]", ylabel="offset estimate [N m]")
    ax_angle.legend(fontsize="small")
    for ax in (ax_angle, ax_d):
        ax.grid(alpha=0.4)

# %%
# Steady-state errors
# -------------------
# SSRMS [deg] in each steady window of the protocol (``steps``: 10-15 s at 40 deg, 20-25 s at 20 deg,
# 30-35 s at 60 deg; ``regulation``: 10-30 s at 40 deg), and the RMS current [mA].
for (case, label), res in results.items():
    ss = ", ".join(f"{v:.3f}" for v in res.metrics.ssrms_deg)
    print(f"{case:40s} {label:17s} SSRMS [deg]: {ss}; RMS current {res.metrics.rms_current_mA:.1f} mA")

plt.show()
