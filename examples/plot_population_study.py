"""
A small population study
========================

Which fraction of participants does a controller hold within 2 deg, and what makes a participant hard? A
population study answers over many virtual participants. Here a population of 10 P1-like legs (sampled
maximal force, activation time constant and electromechanical delay) is regulated by the chapter's NMPC and
by the PID, while the NMPC keeps the nominal P1 model (a model-mismatch study). It runs in this one process
(``workers=1``); ``fesmpc study STUDY.toml --out DIR`` runs the same file on local worker processes or a
Dask cluster.
"""

# %%
# The study file
# --------------
# A study is a TOML file: the population (base participant, size, seed and one distribution per sampled
# parameter), the protocols, the controllers, the plant and whose model the controller has (``nominal``:
# the base participant's, ``own``: the member's). The protocol is the chapter's ``regulation`` shortened from
# 30 s to 15 s (rest until 2 s, then 40 deg), written as a protocol file next to the study file, in a
# temporary folder.
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import tomli_w

from fesmpc.studies import ResultStore
from fesmpc.workflows.study import study

tmp = tempfile.TemporaryDirectory()
folder = Path(tmp.name)
(folder / "regulation_short.toml").write_text(
    'name = "regulation_short"\n'
    'description = "Regulation at 40 deg, shortened from the chapter\'s 30 s to 15 s"\n'
    "duration_s = 15.0\n"
    "reference = [[2.0, 40.0]]\n"
    "[windows]\n"
    "transient = [[2.0, 7.0]]\n"
    "steady = [[7.0, 15.0]]\n"
)
spec = {
    "name": "gallery",
    "protocols": ["regulation_short.toml"],
    "plant": "virtual",
    "model": "nominal",
    "seeds": [0],
    "population": {
        "name": "p1-like",
        "base": "P1",
        "size": 10,
        "seed": 1,
        "parameters": {
            "Fmax": {"dist": "normal", "mean": 1161.4, "sd": 120.0, "low": 850.0, "high": 1500.0},  # [N]
            "Ta": {"dist": "lognormal", "median": 0.16, "sigma": 0.2},  # [s]
            "delay_s": {"dist": "uniform", "low": 0.0, "high": 0.05},  # [s]
        },
    },
    "controller": [{"kind": "nmpc", "iterations": 5}, {"kind": "pid"}],
    "tolerances": {"ssrms_max_deg": 2.0},
}
(folder / "study.toml").write_text(tomli_w.dumps(spec))

# %%
# Run it and write the report
# ---------------------------
# ``fesmpc.workflows.study.study`` runs every trial (10 members x 2 controllers), writes each row to
# Parquet as it completes (a rerun on the same folder skips what is done), then writes ``report.md`` and
# ``report.html``: per controller the distributions of the metrics, the fraction within the tolerances, the
# worst participants and the rank correlation of each metric with each sampled parameter.
outcome = study(str(folder / "study.toml"), folder / "out", workers=1, progress=False)
report = Path(outcome["report_md"]).read_text().splitlines()
first_section = report.index(next(line for line in report if line.startswith("## ")))
print("\n".join(report[:first_section]))  # the summary under the title
first_table = report.index(next(line for line in report if line.startswith("|")))
print("\n".join(report[first_table - 2 : report.index("", first_table)]))  # the fraction within tolerance

# %%
# The metric distribution
# -----------------------
# Every row holds the trial's identity, the member's sampled values (``p_<name>``) and its metrics. Left:
# the worst steady-state RMS error [deg] of each participant under each controller (one dot per
# participant, the 2 deg tolerance dashed). Right: each trial's error against the member's sampled maximal
# force [N]: the further a leg is from the nominal model's 1161 N, the larger the NMPC's offset, while the
# PID's integral action removes it.
rows = [r for r in ResultStore(folder / "out").rows() if r["status"] == "ok"]
controllers = sorted({r["controller"] for r in rows})
fig, (ax_d, ax_s) = plt.subplots(1, 2, figsize=(8.5, 3.8), layout="constrained")
rng = np.random.default_rng(0)  # horizontal jitter of the dots only
for i, c in enumerate(controllers):
    ss = np.array([r["ssrms_max_deg"] for r in rows if r["controller"] == c])
    ax_d.boxplot(ss, positions=[i], widths=0.5, showfliers=False)
    ax_d.plot(i + rng.uniform(-0.12, 0.12, ss.size), ss, "o", color=f"C{i}", alpha=0.8)
    fmax = [r["p_Fmax"] for r in rows if r["controller"] == c]
    ax_s.plot(fmax, ss, "o", color=f"C{i}", label=c)
ax_d.axhline(2.0, color="k", ls="--", lw=1)
ax_d.set_xticks(range(len(controllers)), controllers)
ax_d.set(ylabel="worst steady-state RMS error [deg]", title="10 virtual participants")
ax_s.axvline(1161.4, color="grey", lw=1, label="nominal P1")
ax_s.set(xlabel="sampled Fmax [N]", ylabel="worst steady-state RMS error [deg]", title="error vs. maximal force")
ax_s.legend()
for ax in (ax_d, ax_s):
    ax.grid(alpha=0.4)

tmp.cleanup()
plt.show()
