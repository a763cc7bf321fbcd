"""
The NMPC in real time against a network rig
===========================================

On a rig the controller does not advance the leg itself: the rig is the clock. Every 10 ms it sends a
sensor datagram (angle, torque) and the controller must answer with a stimulation command before the next
one. ``fesmpc rig-sim`` is a simulated rig in its own process that speaks this UDP protocol (the stand-in
for a real-time target, a DAQ program or a microcontroller). Here the chapter's NMPC runs a short session
against it on this machine, and we look at how punctual each sample was.
"""

# %%
# The rig and the protocol
# ------------------------
# ``rig-sim`` runs as a child process (here ``python -m fesmpc rig-sim``, the same program as the
# ``fesmpc rig-sim`` console script). With port 0 it picks a free UDP port and announces it on its first
# line of output: ``rig-sim listening on 127.0.0.1:PORT``. Its leg is P1 on the exact model (add
# ``--plant virtual`` for the virtual participant), ticking on its own clock every 10 ms. The session's
# protocol is a short one written to a temporary folder: 7 s, rest until 1 s, then 40 deg (shortened from
# the chapter's 30 s ``regulation``).
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import fesmpc

tmp = tempfile.TemporaryDirectory()
protocol = Path(tmp.name) / "short_regulation.toml"
protocol.write_text(
    'name = "short_regulation"\n'
    "duration_s = 7.0\n"
    "reference = [[1.0, 40.0]]\n"
    "[windows]\n"
    "transient = [[1.0, 4.0]]\n"
    "steady = [[4.0, 7.0]]\n"
)

# %%
# Run the session
# ---------------
# ``rig="udp://HOST:PORT"`` (a field of :class:`fesmpc.RunConfig`) makes the session drive the network rig
# instead of the in-process leg; the controller and the estimator are the same as in simulation. The rig
# process is always stopped, in the ``finally`` clause, whatever happens to the session.
rig = subprocess.Popen(
    [sys.executable, "-m", "fesmpc", "rig-sim", "--listen", "127.0.0.1:0", "--participant", "P1"],
    stdout=subprocess.PIPE,
    text=True,
)
try:
    announced = re.fullmatch(r"rig-sim listening on (\S+):(\d+)\n", rig.stdout.readline())
    if announced is None:
        raise RuntimeError("rig-sim did not start")
    url = f"udp://{announced.group(1)}:{announced.group(2)}"
    res = fesmpc.run_protocol(str(protocol), "P1", rig=url, controller="nmpc", iterations=5)
finally:
    rig.terminate()  # SIGTERM: rig-sim stops stimulating, prints its statistics and exits
    try:
        rig_output, _ = rig.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        rig.kill()
        rig_output, _ = rig.communicate()
tmp.cleanup()

# %%
# Angle and timing of every sample
# --------------------------------
# Besides the angle [rad] and the current [mA], the time series records each sample's timing: ``lateness``
# [s], how late the sample started after it was due, ``step_time`` [s], the time spent in the controller's
# step, and ``latency`` [s], from reading the sensors to sending the stimulation.
# All three should stay far below the 10 ms period; a sample that could not be answered in time is a missed
# deadline, skipped so that the schedule stays aligned (and every one is an event in the result).
s = res.series
fig, (ax_angle, ax_time) = plt.subplots(2, 1, sharex=True, figsize=(7.5, 6.0), layout="constrained")
ax_angle.plot(s.t, np.degrees(s.theta), label="measured (rig-sim)")
ax_angle.plot(s.t, np.degrees(s.theta_ref), "k--", lw=1, label="reference")
ax_angle.set(ylabel="knee angle [deg]", title="NMPC against rig-sim over UDP, in real time")
ax_angle.legend()
ax_time.plot(s.t, s.latency * 1e3, ".", ms=2, label="read to write")
ax_time.plot(s.t, s.step_time * 1e3, ".", ms=2, label="controller step")
ax_time.plot(s.t, s.lateness * 1e3, ".", ms=2, label="lateness")
ax_time.axhline(10.0, color="r", lw=1, label="period (10 ms)")
ax_time.set(xlabel="time [s]", ylabel="time per sample [ms]", yscale="log", ylim=(1e-3, 20))
ax_time.legend(loc="upper left", ncol=2, fontsize="small")
for ax in (ax_angle, ax_time):
    ax.grid(alpha=0.4)

# %%
# The session's summary
# ---------------------
# ``metadata["timing"]`` summarises the session's timing (``overruns``: samples answered after the next one
# was due, the missed deadlines; lateness in ms), ``metadata["stop_reason"]`` says how it ended, and
# ``events`` lists every intervention of the safety supervisor (each missed deadline is a
# ``deadline_missed`` event). On a shared or busy machine a few missed deadlines are normal; on the rig's
# side, ``rig-sim`` prints its own statistics when it exits. (The SSRMS window, 4-7 s, catches the end of the
# transient: the protocol is short.)
timing = res.metadata["timing"]
missed = [e for e in res.events if e["kind"] == "deadline_missed"]
print(f"stop reason: {res.metadata['stop_reason']}; {len(s)} samples over {s.t[-1] + 0.01:.2f} s")
print(
    f"missed deadlines: {timing['overruns']:.0f} ({len(missed)} deadline_missed events), "
    f"skipped samples: {timing['skipped_samples']:.0f}"
)
print(
    f"lateness median {timing['lateness_median_ms']:.3f} ms, p99 {timing['lateness_p99_ms']:.3f} ms, "
    f"max {timing['lateness_max_ms']:.3f} ms; controller step median {np.median(s.step_time) * 1e6:.0f} us"
)
print(f"SSRMS over 4-7 s: {res.metrics.ssrms_deg[0]:.3f} deg")
print("event kinds:", ", ".join(sorted({e["kind"] for e in res.events})) or "none")
stats = re.search(r"^rig-sim stats (\{.*\})$", rig_output, re.M)
if stats:
    rs = json.loads(stats.group(1))
    print(
        f"rig-sim: {rs['ticks']} ticks, {rs['commands']} commands, {rs['commands_late']} late, "
        f"{rs['watchdog_trips']} watchdog trips; command latency median {rs['command_latency_us']['median']:.0f} us"
    )

plt.show()
