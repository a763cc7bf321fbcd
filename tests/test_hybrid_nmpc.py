"""The hybrid NMPC and switching with an NMPC in closed loop (issue 21's done means; the hybrid NMPC against
the switching on the full protocol is in ``tests/test_hybrid_trial.py``): switching with an NMPC on each
actuator holds every window; the motor weight's extremes are all motor and the muscle as far as its fitness
allows; the report's summary reads the switching against the curve; bad settings are refused."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import fesmpc
from fesmpc.analysis.hybridreport import fitness_on_curve, hybrid_summary, tradeoff_curve
from fesmpc.errors import InputError


def test_switching_with_an_nmpc_on_each_actuator_holds_every_window() -> None:
    res = fesmpc.run_protocol("hybrid", "P3", controller="switching-nmpc", iterations=2, step="bb")
    assert max(res.metrics.ssrms_deg) < 1.0
    assert res.metrics.handovers >= 2
    assert res.metadata["controller_settings"]["fes"] == {"iterations": 2, "step": "bb"}


def _short_protocol(tmp_path: Path, seconds: float) -> str:
    """Protocol ``hybrid`` cut to ``seconds`` (a protocol file)."""
    steady = [[10.0 * i, 10.0 * (i + 1)] for i in range(1, int(seconds // 10))]
    p = tmp_path / "short.toml"
    p.write_text(
        f'name = "short-hybrid"\nduration_s = {seconds}\nreference = [[5.0, 40.0]]\nload_lb = 15.0\n'
        f"fatigue = true\nmotor = true\n\n[windows]\ntransient = [[5.0, 10.0]]\nsteady = {steady}\n"
        f"current = [5.0, {seconds}]\n",
        encoding="utf-8",
    )
    return str(p)


def test_the_extremes_of_the_motor_weight_are_all_motor_and_all_muscle(tmp_path: Path) -> None:
    proto = _short_protocol(tmp_path, 60.0)
    motor = fesmpc.run_protocol(proto, "P1", controller="hybrid-nmpc", motor_weight=1e-3)
    muscle = fesmpc.run_protocol(proto, "P1", controller="hybrid-nmpc", motor_weight=1e3)
    steady = motor.series.t >= 10.0
    assert np.max(motor.series.u[steady]) < 0.01 and motor.metrics.final_fitness > 0.999  # the muscle rests
    assert np.max(np.abs(muscle.series.motor_Nm[steady])) < 0.5  # the muscle holds while it can
    assert muscle.metrics.final_fitness < 0.9
    for res in (motor, muscle):
        assert max(res.metrics.ssrms_deg) < 1.0


def test_the_summary_reads_the_switching_against_the_curve() -> None:
    rows = [
        {"participant_name": "P", "plant": "exact", "controller": c, "worst_ssrms_deg": 0.1, "max_dev_deg": 0.05,
         "max_handover_dev_deg": h, "motor_rms_Nm": x, "final_fitness": f}
        for c, h, x, f in (
            ("nmpc", None, 0.0, 0.6), ("switching-pid", 0.09, 20.0, 0.9), ("hybrid-nmpc", None, 18.0, 0.9)
        )
    ]  # fmt: skip
    tradeoff = [
        {"participant_name": "P", "controller": "hybrid-nmpc", "motor_weight": w, "motor_rms_Nm": x, "final_fitness": f}
        for w, x, f in ((1.0, 18.0, 0.9), (0.3, 26.0, 1.0))
    ]
    s = hybrid_summary(rows, tradeoff)["P"]
    assert s["fitness_switching_vs_curve"]["switching-pid"] == (0.9, pytest.approx(0.925))
    assert s["hybrid_max_dev_deg"] == 0.05 and s["fes_only_worst_ssrms_deg"] == 0.1
    assert fitness_on_curve(tradeoff_curve(tradeoff, "P"), 30.0) is None  # outside the swept range


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"controller": "hybrid-nmpc", "motor_weight": 0.0}, "motor_weight"),
        ({"controller": "hybrid-nmpc", "motor_weight": math.inf}, "motor_weight"),
        ({"controller": "nmpc", "motor_weight": 1.0}, "motor_weight"),
        ({"controller": "hybrid-nmpc", "observer": "fatigue"}, "observer"),
    ],
)
def test_bad_hybrid_settings_are_refused_naming_the_option(options: dict, message: str) -> None:
    with pytest.raises(InputError, match=message):
        fesmpc.run_protocol("hybrid", "P1", **options)


def test_a_hybrid_controller_needs_the_knee_motor() -> None:
    for controller in ("hybrid-nmpc", "switching-nmpc"):
        with pytest.raises(InputError, match="knee motor"):
            fesmpc.run_protocol("regulation", "P1", controller=controller)


class _BrokenObserver:
    """A fatigue observer whose estimates went bad (a test double of the observer's interface)."""

    kind = "fatigue"
    motor_held_Nm = 0.0

    def model_disturbance(self) -> tuple[float, float, float]:
        return math.nan, math.nan, math.nan

    def check_references(self, angles: list[float]) -> None:
        """Any angle."""


def test_bad_observer_estimates_are_a_failure_not_a_frozen_command() -> None:
    from fesmpc.control.base import InvalidEstimateError
    from fesmpc.control.hybrid_nmpc import HybridNMPC
    from fesmpc.control.reference import ReferenceSchedule, ReferenceTrajectory
    from fesmpc.model import KneeModel

    part = fesmpc.load_participant("P1")
    ctrl = HybridNMPC.for_participant(part, _BrokenObserver())
    model = KneeModel(part.params)
    ctrl.set_reference(
        ReferenceTrajectory(model, ReferenceSchedule.from_degrees([(0.0, 40.0)]), 0.01, 10, ctrl.horizon)
    )
    with pytest.raises(InvalidEstimateError, match="observer's estimates must be finite"):
        ctrl.step(np.array([0.8, 0.0, 0.2]), 0)
