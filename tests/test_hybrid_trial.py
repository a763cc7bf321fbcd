"""The built-in ``hybrid`` protocol through ``run_protocol`` and ``fesmpc run`` (issue 21, items 4 and 5 in
part): on the exact hybrid leg, stimulation alone loses 40 deg with 15 lb as the muscle tires, while
fatigue-based switching (a PID on each actuator, the fatigue observer's fitness) and the hybrid NMPC hold it,
the hybrid NMPC closer than any hand-over and (P1) with the muscle as fit at the switching's motor effort;
the hybrid metrics in the result and the JSON; the log and its conversion carry the motor's columns; what
cannot run is refused."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

import fesmpc
from fesmpc.analysis.hybridreport import fitness_on_curve, tradeoff_curve
from fesmpc.errors import InputError
from fesmpc.results import TimeSeries
from fesmpc.results.metrics import hybrid_metrics
from fesmpc.runtime.log import log_to_result
from fesmpc.workflows.hybrid import max_steady_deviation_deg


@pytest.mark.parametrize("name", ["P1", "P2", "P3"])
def test_switching_holds_the_hybrid_protocol_where_stimulation_alone_loses_it(name):
    proto = fesmpc.load_protocol("hybrid")
    assert proto.motor and proto.duration_s == 240.0 and len(proto.steady_windows) == 23
    switching = fesmpc.run_protocol("hybrid", name, controller="switching-pid")
    m = switching.metrics
    assert max(m.ssrms_deg) < 1.0  # every 10 s window, hand-overs included
    assert m.handovers >= 2 and m.max_handover_dev_deg < 0.5
    assert [h["to"] for h in switching.metadata["handovers"]][:2] == ["motor", "fes"]
    assert 0.0 < m.time_on_fes_s < 235.0 and m.motor_rms_Nm > 5.0
    assert np.max(np.abs(switching.series.motor_Nm)) <= fesmpc.load_participant(name).motor.tau_max_Nm
    for controller in ("pid", "nmpc"):  # the chapter's controllers on the muscle alone (the motor at 0 N m)
        alone = fesmpc.run_protocol("hybrid", name, controller=controller)
        assert max(alone.metrics.ssrms_deg) > 5.0, controller
        assert alone.metrics.motor_rms_Nm == 0.0 and alone.metrics.handovers is None
        if controller == "pid":  # holding as long as it can tires the muscle more than the switching does
            assert alone.metrics.final_fitness < m.final_fitness - 0.3
    # the hybrid NMPC (2 Barzilai-Borwein iterations a step, as fast as the tests need) holds it closer than any
    # hand-over of the switching, both actuators working within their bounds
    fast = {"controller": "hybrid-nmpc", "iterations": 2, "step": "bb"}
    hyb = fesmpc.run_protocol("hybrid", name, **fast)
    assert max(hyb.metrics.ssrms_deg) < 1.0
    assert max_steady_deviation_deg(hyb) < m.max_handover_dev_deg
    assert np.nanmax(np.abs(hyb.series.motor_Nm)) <= fesmpc.load_participant(name).motor.tau_max_Nm
    assert hyb.metrics.motor_rms_Nm > 1.0 and hyb.metrics.rms_current_mA > 0.0
    assert hyb.metadata["controller_settings"]["motor_weight"] == 1.0
    if name == "P1":  # at the switching's motor effort, the hybrid NMPC's curve ends with the muscle as fit
        rows = [
            {"participant_name": name, "controller": "hybrid-nmpc", "motor_weight": w}
            | {"motor_rms_Nm": r.metrics.motor_rms_Nm, "final_fitness": r.metrics.final_fitness}
            for w, r in ((1.0, hyb), (0.3, fesmpc.run_protocol("hybrid", name, motor_weight=0.3, **fast)))
        ]
        curve = tradeoff_curve(rows, name)  # the two bracket the switching's motor effort
        on_curve = fitness_on_curve(curve, m.motor_rms_Nm)
        assert on_curve is not None and on_curve >= m.final_fitness
        assert curve[0][2] == 1.0 and curve[0][1] < curve[1][1]  # more motor weight: less motor, more tired


def test_the_hybrid_metrics_of_a_known_record():
    n = 1000  # 10 s at 100 Hz, regulation from 1 s, the motor holding 10 N m from 3 s to 7 s
    t = np.arange(n) * 0.01
    ref = np.where(t >= 1.0, math.radians(40.0), np.nan)
    theta = np.where(t >= 1.0, math.radians(40.0), math.radians(90.0))
    theta[450] += math.radians(0.3)  # a deviation 2 s after the first hand-over (within its window)
    motor = np.where((t >= 3.0) & (t < 7.0), 10.0, 0.0)
    omega = np.full(n, 0.1)
    z = np.zeros(n)
    series = TimeSeries(
        t=t, theta=theta, theta_true=theta, theta_ref=ref, omega_est=omega, a_est=z, a_true=z,
        mu_true=np.linspace(1.0, 0.5, n), u_cmd=z, u=z, current_mA=z, torque=z, step_time=z, cost=z, iterations=z,
        motor_cmd_Nm=motor, motor_Nm=motor,
    )  # fmt: skip
    m = hybrid_metrics(series, (1.0, 10.0), [(3.0, "motor"), (7.0, "fes")], 0.01)
    assert m["motor_rms_Nm"] == pytest.approx(10.0 * math.sqrt(4.0 / 9.0))
    assert m["motor_energy_J"] == pytest.approx(10.0 * 0.1 * 4.0)
    assert m["handovers"] == 2 and m["max_handover_dev_deg"] == pytest.approx(0.3, abs=1e-9)
    assert m["time_on_fes_s"] == pytest.approx(2.0 + 3.0)  # 1-3 s and 7-10 s
    assert m["final_fitness"] == pytest.approx(0.5)


def _cli(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fesmpc", *args], capture_output=True, text=True, cwd=cwd)


def test_fesmpc_run_hybrid_prints_the_hybrid_metrics_and_logs_the_motor(tmp_path):
    out = _cli(
        "run", "hybrid", "--participant", "P1", "--controller", "switching-pid", "--json", "--log", "s.jsonl",
        cwd=tmp_path,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    for key in ("motor_rms_Nm", "motor_energy_J", "handovers", "max_handover_dev_deg", "final_fitness"):
        assert key in d and d[key] is not None, key
    assert d["handovers"] >= 2 and max(d["ssrms_deg"]) < 1.0
    back = log_to_result(tmp_path / "s.jsonl", tmp_path / "converted")
    assert back.series.has_motor and np.max(back.series.motor_Nm) > 5.0
    header = (tmp_path / "converted" / "timeseries.csv").read_text().splitlines()[0].split(",")
    assert "motor_Nm" in header and "motor_cmd_Nm" in header
    one = _cli("run", "regulation", "--participant", "P1", "--json", cwd=tmp_path)
    assert one.returncode == 0 and not any(k.startswith("motor") or k == "handovers" for k in json.loads(one.stdout))


@pytest.mark.parametrize(
    ("protocol", "options", "message"),
    [
        ("regulation", {"controller": "switching-pid"}, "switching-pid drives the knee motor"),
        ("hybrid", {"controller": "switching-pid", "observer": "fatigue"}, "runs on its own fatigue observer"),
    ],
)
def test_what_the_hybrid_machine_cannot_run_is_refused_before_anything_opens(protocol, options, message):
    with pytest.raises(InputError, match=message):
        fesmpc.run_protocol(protocol, "P1", **options)


def test_a_hybrid_protocol_on_a_rig_file_is_refused_before_anything_opens(tmp_path):
    rig = tmp_path / "rig.toml"  # a stimulator and an encoder: no knee motor (the ports are never opened)
    rig.write_text(
        '[stimulator]\ndevice = "rehastim2"\nport = "/dev/ttyUSB0"\nchannel = 1\npulse_width_us = 300\n'
        'frequency_hz = 33\n[angle]\ndevice = "serial-encoder"\nport = "/dev/ttyACM0"\ncounts_per_rev = 4000\n'
    )
    with pytest.raises(InputError, match=r"drives the knee motor, .* a rig file has no motor"):
        fesmpc.run_protocol("hybrid", "P1", controller="switching-pid", rig=str(rig))
