"""
NMPC against PID under fatigue
==============================

The chapter's fourth protocol, ``fatigue``: 15 lb on the machine arm, the muscle tiring (Riener-type
fitness), 60 s of regulation at 40 deg between two isometric tests with the arm locked (2 s before, 30 s
after). The chapter found that the PID holds the angle better but stimulates harder, so the muscle is more
tired afterwards (a lower normalised torque-time integral, NT-T). Here both controllers run it on the virtual
participant P1 with the same seed, so they face the same leg.
"""

# %%
# Run both controllers
# --------------------
# The built-in protocol runs in a couple of seconds per controller, so it is used in full. The result of a
# protocol with isometric tests also holds them: ``isometric_pre`` and ``isometric_post``.
import matplotlib.pyplot as plt
import numpy as np

import fesmpc

runs = {
    "NMPC": fesmpc.run_protocol("fatigue", "P1", plant="virtual", controller="nmpc", iterations=5, seed=0),
    "PID": fesmpc.run_protocol("fatigue", "P1", plant="virtual", controller="pid", seed=0),
}

# %%
# Angle, current and fitness over the regulation
# ----------------------------------------------
# Every trial's time series has the measured angle ``theta`` [rad], the reference ``theta_ref`` [rad], the
# delivered current ``current_mA`` [mA] and, on a simulated leg, the true fitness ``mu_true`` [-] (1 = fresh).
# Time is from the start of the regulation [s]. Look at the angle drifting away from 40 deg under the NMPC
# as the muscle tires (its model assumes a fresh muscle), while the PID's integral action raises the
# current to compensate, and so tires the muscle faster.
fig, (ax_angle, ax_current, ax_fit) = plt.subplots(3, 1, sharex=True, figsize=(7.5, 8.0), layout="constrained")
for i, (name, res) in enumerate(runs.items()):
    s = res.series
    ax_angle.plot(s.t, np.degrees(s.theta), color=f"C{i}", label=name)
    ax_current.plot(s.t, s.current_mA, color=f"C{i}", label=name)
    ax_fit.plot(s.t, s.mu_true, color=f"C{i}", label=name)
s = runs["NMPC"].series
ax_angle.plot(s.t, np.degrees(s.theta_ref), "k--", lw=1, label="reference")
ax_angle.set(ylabel="knee angle [deg]", ylim=(20, 95))
ax_current.set(ylabel="current [mA]")
ax_fit.set(ylabel="fitness [-]", xlabel="time [s]")
for ax in (ax_angle, ax_current, ax_fit):
    ax.grid(alpha=0.4)
    ax.legend(loc="best", fontsize="small")
fig.suptitle("P1, fatigue protocol, virtual participant")

# %%
# The isometric test after the regulation
# ---------------------------------------
# After the regulation the arm is locked at 40 deg and the muscle stimulated at a constant 0.6 (normalised)
# for 30 s. The torque [N m], divided by the peak torque of the test before the regulation, shows how much
# force the muscle has left; its time integral is the NT-T [s] (higher: less fatigued).
fig, ax = plt.subplots(figsize=(7.5, 3.5), layout="constrained")
for i, (name, res) in enumerate(runs.items()):
    post, peak = res.isometric_post, res.metrics.peak_torque_Nm
    ax.plot(post.t, post.torque / peak, color=f"C{i}", label=f"{name} (NT-T = {res.metrics.ntt_s:.1f} s)")
ax.set(xlabel="time [s]", ylabel="torque / pre-test peak [-]", title="isometric test after regulation")
ax.grid(alpha=0.4)
ax.legend()

# %%
# The metrics
# -----------
# SSRMS [deg] over 10-60 s, RMS current [mA] over 5-60 s, the pre-test peak torque [N m] and the NT-T [s].
for name, res in runs.items():
    m = res.metrics
    print(
        f"{name:5s} SSRMS {m.ssrms_deg[0]:.3f} deg, RMS current {m.rms_current_mA:.1f} mA, "
        f"peak torque {m.peak_torque_Nm:.1f} N m, NT-T {m.ntt_s:.2f} s"
    )

plt.show()
