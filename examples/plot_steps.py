"""
Simulate the changing-reference protocol
========================================

The chapter's second protocol, ``steps``, asks the knee to hold 40 deg, then 20 deg, then 60 deg of flexion
(35 s in all, the reference switched on at 5 s). Here the chapter's NMPC (5 gradient iterations per 10 ms
step) for participant P1 runs it twice: on the *exact* plant (the controller's own model, an ideal sensor)
and on the *virtual participant* (a seeded leg with parameter errors, a 30 ms electromechanical delay, an
encoder and slow fatigue, the stand-in for the chapter's experiments).
"""

# %%
# Run the protocol
# ----------------
# :func:`fesmpc.run_protocol` runs one built-in protocol (or a protocol file) and returns a
# :class:`fesmpc.TrialResult`. Every keyword is a field of :class:`fesmpc.RunConfig`; the virtual
# participant is drawn from ``seed``, so the same seed gives the same leg.
import matplotlib.pyplot as plt

import fesmpc
import fesmpc.analysis

exact = fesmpc.run_protocol("steps", "P1", plant="exact", controller="nmpc", iterations=5)
virtual = fesmpc.run_protocol("steps", "P1", plant="virtual", controller="nmpc", iterations=5, seed=0)

# %%
# Plot both trials
# ----------------
# :func:`fesmpc.analysis.plot_trial` draws the chapter's three panels: (a) the knee angle [deg] with the
# reference (dashed), (b) the stimulation current [mA] and (c) the activation [-] (estimated solid, the
# simulated leg's true activation dotted). Passing the same three Axes twice overlays the two trials, as the
# chapter's Fig. 4.3 does. Look at the steady parts of each step: the exact plant sits on the reference,
# while the virtual participant keeps a small offset (the NMPC has no integral action), largest at 20 deg.
fig, axes = plt.subplots(3, 1, sharex=True, figsize=(7.5, 8.0), layout="constrained")
fesmpc.analysis.plot_trial(exact, ax=axes, label="exact model")
fesmpc.analysis.plot_trial(virtual, ax=axes, label="virtual participant")
fig.suptitle("P1, changing reference, NMPC (5 iterations)")

# %%
# The metrics
# -----------
# ``metrics.ssrms_deg`` holds the steady-state RMS angle error [deg] of each steady window of the protocol
# (10-15 s at 40 deg, 20-25 s at 20 deg, 30-35 s at 60 deg) and ``metrics.rms_current_mA`` the RMS
# stimulation current [mA] over the regulation. ``metrics.step_time_us`` is the controller's time per step.
for name, res in (("exact model", exact), ("virtual participant", virtual)):
    m = res.metrics
    windows = ", ".join(f"{v:.3f}" for v in m.ssrms_deg)
    print(
        f"{name:20s} SSRMS per window [deg]: {windows}; RMS current {m.rms_current_mA:.1f} mA; "
        f"median step {m.step_time_us['median']:.0f} us"
    )

plt.show()
