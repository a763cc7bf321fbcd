"""
Identify a simulated participant
================================

A new person is measured with the identification battery (passive pendulum drops, a current staircase, and
isometric contractions at four angles and in steps with the arm locked, then a free leg under
pseudo-random stimulation), and the knee model is fitted to the data with standard errors. Here the
"person" is a simulated leg whose parameters are known, participant P2, so the fit can be compared with
the truth; the fit starts from P1's file (the template). The fitted participant file then drives the NMPC on
P2's leg. This is what ``fesmpc collect-id --skip-fatigue`` and ``fesmpc identify`` do on the command
line; the optional 60 s fatigue test is left out to keep the example short.
"""

# %%
# Collect the battery
# -------------------
# ``fesmpc.identification.battery.collect`` runs the tests in order on the leg that a
# :class:`fesmpc.RunConfig` describes (here the exact plant with realistic sensors: a 4000 counts/rev
# encoder and 0.2 N m of load-cell noise) and saves each under ``battery/<test>/``, in a temporary folder.
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import fesmpc
from fesmpc.identification import FitOptions, SegmentInputs, identify, load_battery
from fesmpc.identification.battery import BATTERY, collect

tmp = tempfile.TemporaryDirectory()
folder = Path(tmp.name)
tests = [t for t in BATTERY if t != "fatigue"]  # --skip-fatigue
leg = fesmpc.RunConfig(participant="P2", plant="exact", encoder_counts=4000, torque_noise_Nm=0.2)
trials = collect(leg, folder / "battery", tests=tests)
for test, res in trials.items():
    print(f"{test:12s} {res.series.t[-1] + 0.01:5.1f} s, at most {res.series.current_mA.max():4.1f} mA")

# %%
# Fit the model
# -------------
# The shank-foot mass [kg], centre of mass [m] and inertia [kg m^2] are inputs, not fitted (every passive
# torque scales with them): here P2's own; in a lab they come from body mass and shank length
# (``fesmpc.identification.winter_segment``). ``fesmpc.identification.identify`` fits the rest in
# stages (passive, active with the electromechanical delay, force-velocity, then all jointly) and reports
# each parameter with its standard error and status (``measured``, ``fixed``, ``template``, ...).
truth = fesmpc.load_participant("P2")
segment = SegmentInputs(truth.params.m, truth.params.l, truth.params.J, source="P2's own")
fit = identify(load_battery(folder / "battery"), FitOptions(segment=segment, name="fitted"))
fitted_file = fit.write(folder / "fitted.toml")  # a participant file like the built-in ones
print(f"fit: {fit.simulations} model simulations in {fit.elapsed_s:.1f} s, delay {fit.delay_s * 1000:.0f} ms")


def true_value(name):
    if name in ("I_thr_mA", "I_sat_mA"):
        return getattr(truth.stimulation, name)
    return getattr(truth.params, name)


measured = {n: e for n, e in fit.estimates.items() if e.status == "measured"}
for n, e in measured.items():
    print(f"  {n:10s} {e.value:10.5g} +- {e.se:8.2g}   true {true_value(n):10.5g}")

# %%
# Fitted against true parameters
# ------------------------------
# Each measured parameter's error, in standard errors: ``(estimate - truth) / se``. An honest fit puts nearly
# all of them within +-3 (the shaded band); the relative error [%] is written beside each bar.
names = list(measured)
z = [(measured[n].value - true_value(n)) / measured[n].se for n in names]
rel = [100 * (measured[n].value / true_value(n) - 1) for n in names]
fig, ax = plt.subplots(figsize=(6.5, 4.5), layout="constrained")
ax.axvspan(-3, 3, color="C2", alpha=0.15, label="within 3 standard errors")
ax.barh(names, z, color="C0")
for i, r in enumerate(rel):
    ax.annotate(f"{r:+.2f} %", (max(z[i], 0) + 0.1, i), va="center", fontsize="small")
ax.axvline(0, color="k", lw=0.8)
ax.invert_yaxis()
ax.set(xlabel="(estimate - truth) / standard error [-]", title="P2 identified from its battery", xlim=(-4, 5))
ax.legend(loc="lower right")

# %%
# The data and the fitted model
# -----------------------------
# ``IdentificationResult.predictions()`` simulates every test with the fitted
# parameters. The free-leg test (its first 12 s of 32 s): the measured knee angle [deg] (encoder-quantised)
# under pseudo-random stimulation from 2 s on, and the fitted model's prediction on top of it.
unit, meas, pred = fit.predictions()["dynamic"][0]  # one unit: the whole test
t = np.arange(len(meas[0])) * fit.battery["dynamic"].dt
fig, ax = plt.subplots(figsize=(7.0, 3.5), layout="constrained")
ax.plot(t, np.degrees(meas[0]), label="measured")
ax.plot(t, np.degrees(pred[0]), "--", label="fitted model")
ax.set(xlabel="time [s]", ylabel="knee angle [deg]", title="free leg, pseudo-random stimulation", xlim=(0, 12))
ax.grid(alpha=0.4)
ax.legend()

# %%
# Regulate the leg with the fitted file
# -------------------------------------
# The fitted file is a participant like P1: :func:`fesmpc.run_protocol` takes its path. With
# ``plant_participant="P2"`` the simulated leg is the true P2 while the NMPC uses the fitted model (its
# current reaches the leg through P2's own threshold and saturation). Beside it: the NMPC that knows the truth,
# and the NMPC built on the template P1 (what you would have without identifying P2). Look at the steady
# state after 10 s: the fitted model holds 40 deg like the truth (its line lies under the truth's), the
# template does not.
controllers = {"fitted file": str(fitted_file), "true P2": "P2", "template P1 (not identified)": "P1"}
fig, ax = plt.subplots(figsize=(7.0, 3.8), layout="constrained")
for label, participant in controllers.items():
    res = fesmpc.run_protocol("regulation", participant, plant="exact", plant_participant="P2")
    ax.plot(res.series.t, np.degrees(res.series.theta), label=label)
    print(f"NMPC on {label:28s} SSRMS {res.metrics.ssrms_deg[0]:.3f} deg")
ax.plot(res.series.t, np.degrees(res.series.theta_ref), "k--", lw=1, label="reference")
ax.set(xlabel="time [s]", ylabel="knee angle [deg]", title="regulation of P2's leg")
ax.grid(alpha=0.4)
ax.legend()

tmp.cleanup()
plt.show()
