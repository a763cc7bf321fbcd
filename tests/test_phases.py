"""The one phase runner: the fatigue protocol's isometric tests around its regulation run as phases on one
rig, and a phase that stops ends the trial, with nothing stimulated after it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from fesmpc.experiments.run import run_protocol
from fesmpc.plant.leg import SimulatedLeg

DATA = Path(__file__).with_name("data")


def test_nothing_is_stimulated_after_the_supervisor_aborts_the_regulation(monkeypatch):
    """The fatigue protocol (isometric test, regulation, isometric test): the angle sensor goes stale for a
    second in the middle of the regulation, so the supervisor aborts it (50 bad readings in a row). The
    post-fatigue isometric test, which stimulates at 0.6, must not run: no post series, no NT-T, and the
    stimulation stays zero from the abort on."""
    real_read = SimulatedLeg.read

    def read(self: SimulatedLeg):
        r = real_read(self)
        if self.locked_angle is None and 2.0 <= self.t < 3.0:  # free (the regulation), 1.5 s after it began
            return dataclasses.replace(r, fresh=False)
        return r

    monkeypatch.setattr(SimulatedLeg, "read", read)
    res = run_protocol(str(DATA / "short_fatigue.toml"), "P1")
    assert res.metadata["stop_reason"].startswith("stopped by the supervisor")
    assert res.isometric_pre is not None and len(res.isometric_pre) > 0  # the isometric test before the regulation ran
    assert res.isometric_post is None and res.metrics.ntt_s is None  # the one after it did not
    kinds = [e["kind"] for e in res.events]
    assert "abort" in kinds and kinds.count("sensor_stale") == 1
    s = res.series
    assert len(s) < round(6.0 / 0.01)  # the regulation stopped early
    assert np.all(s.u[s.t >= 1.5] == 0.0)  # off from the first stale reading on
    assert s.u.max() > 0.1  # it had been regulating
