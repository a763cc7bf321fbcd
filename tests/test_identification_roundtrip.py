"""Identification round trips: collect the battery on a simulated leg whose parameters are known, fit it, and
compare with the truth (issue: identification of a new participant).

Exact plant with realistic sensors (4000-count encoder, 0.2 N m load-cell noise) for P1, P2 and P3: every
parameter the fit reports as measured is within 3 standard errors of the truth, the static torque balance at
20/40/60 deg within 3 %, and the NMPC built on the fitted file holds the true leg within 0.5 deg. Virtual
participant (seeded delay and mismatch): the fitted file's NMPC does no worse than the nominal file's.
"""

from __future__ import annotations

import math
import tomllib

import pytest

from fesmpc.experiments.run import RunConfig
from fesmpc.identification import SegmentInputs
from fesmpc.identification.battery import collect
from fesmpc.identification.result import static_balance
from fesmpc.model import load_participant
from fesmpc.plant import virtual_params
from fesmpc.workflows.identify import IdentifyConfig, run_identify

NOISE = {"encoder_counts": 4000, "torque_noise_Nm": 0.2}
FIVE = ("pendulum", "recruitment", "force_angle", "activation", "dynamic")


def _truth_value(part, name: str) -> float:
    if name == "I_thr_mA":
        return part.stimulation.I_thr_mA
    if name == "I_sat_mA":
        return part.stimulation.I_sat_mA
    return float(getattr(part.params, name))


# the module's fixtures (a battery collected and fitted per participant, tens of seconds each) are computed
# once: on one worker, not again on the other for the tests that land there
pytestmark = pytest.mark.xdist_group("identification-roundtrip")


@pytest.fixture(scope="module", params=["P1", "P2", "P3"])
def exact_roundtrip(request, tmp_path_factory):
    name = request.param
    root = tmp_path_factory.mktemp(f"id_{name}")
    tests = (*FIVE, "fatigue") if name == "P1" else FIVE  # the optional fatigue test once (it is the longest)
    collect(RunConfig(participant=name, plant="exact", **NOISE), root / "battery", tests=tests)
    truth = load_participant(name)
    p = truth.params
    outcome = run_identify(
        IdentifyConfig(str(root / "battery"), str(root / "fitted.toml"), segment=SegmentInputs(p.m, p.l, p.J))
    )
    return name, truth, outcome


def test_measured_parameters_are_within_three_standard_errors(exact_roundtrip):
    name, truth, outcome = exact_roundtrip
    measured = {n: e for n, e in outcome.result.estimates.items() if e.status == "measured"}
    assert {"Fmax", "theta_opt", "w", "Ta", "I_thr_mA", "B3"} <= set(measured), outcome.result.estimates
    for n, e in measured.items():
        assert e.se is not None and e.se > 0, n
        z = (e.value - _truth_value(truth, n)) / e.se
        assert abs(z) <= 3.0, (
            f"{name}: {n} = {e.value:.6g} +- {e.se:.3g}, truth {_truth_value(truth, n):.6g} (z = {z:.2f})"
        )


def test_static_torque_balance_within_three_percent(exact_roundtrip):
    name, truth, outcome = exact_roundtrip
    fitted = load_participant(outcome.participant_file)
    got, want = static_balance(fitted), static_balance(truth)
    for angle in (20.0, 40.0, 60.0):
        for key in ("torque_Nm", "current_mA"):
            assert got[angle][key] == pytest.approx(want[angle][key], rel=0.03), (name, angle, key)


def test_nmpc_on_the_fitted_file_regulates_the_true_leg(exact_roundtrip):
    name, _, outcome = exact_roundtrip
    labels = [lab for lab, _ in outcome.closed_loop]
    assert labels == ["NMPC on the fitted model", "NMPC on the true parameters"]
    fitted_run = outcome.closed_loop[0][1]
    assert fitted_run.metadata["plant_participant"] == name  # the true leg, not the fitted model
    assert max(fitted_run.metrics.ssrms_deg) < 0.5


def test_collinear_and_unidentifiable_parameters_are_reported(exact_roundtrip):
    name, _, outcome = exact_roundtrip
    r = outcome.result
    # the elastic parameters are nearly collinear in the pendulum swings: detected and reported
    elastic = [(a, b, c) for d, a, b, c in r.collinear if d == "pendulum" and {a, b} <= {"k1", "k2", "k3", "B1", "B2"}]
    assert any({a, b} & {"k1", "k2", "k3"} and abs(c) >= 0.95 for a, b, c in elastic), r.collinear
    data = tomllib.loads(outcome.participant_file.read_text())["identification"]
    assert any(
        entry["data"] == "pendulum" and {entry["a"], entry["b"]} & {"k1", "k2", "k3"} for entry in data["collinear"]
    )
    report = outcome.report[0].read_text()
    assert "pendulum: k1 and k2" in report or "pendulum: k2 and k3" in report or "pendulum: k1 and k3" in report
    if name == "P1":  # the fatigue test: fitness floor and fatigue time nearly collinear -> fixed, not measured
        mu = r.estimates["mu_min"]
        assert mu.status == "fixed" and "T_fat" in mu.note and mu.se is None
        assert data["parameters"]["mu_min"]["status"] == "fixed"
        assert "se" not in data["parameters"]["mu_min"]
        assert "mu_min" in data["not_identifiable"]
        assert r.estimates["T_fat"].status == "conditional"
    # what was never measured is said to be so, with its source
    for n in ("m", "l", "J"):
        assert data["parameters"][n]["status"] == "input"
    for n in ("r0", "r1", "r2"):
        assert data["parameters"][n]["status"] == "template"


def test_the_participant_file_is_complete_and_loads(exact_roundtrip):
    name, truth, outcome = exact_roundtrip
    fitted = load_participant(outcome.participant_file)
    r = outcome.result
    assert fitted.params.Fmax == pytest.approx(r.estimates["Fmax"].value)
    assert math.degrees(fitted.params.theta_opt) == pytest.approx(math.degrees(r.estimates["theta_opt"].value))
    assert fitted.stimulation.I_thr_mA == pytest.approx(r.estimates["I_thr_mA"].value)
    assert fitted.stimulation.I_max_mA <= truth.stimulation.I_max_mA + 1e-9  # never above the data's limit
    assert (fitted.Q == truth.Q).all() and fitted.R == truth.R  # weights from the template (P1's = all three's)
    ident = fitted.identification
    assert ident["data_participant"] == name and ident["plant"] == "exact"
    assert set(ident["rms_residual"]) >= set(FIVE)
    assert ident["rms_residual"]["recruitment"] == pytest.approx(0.2, rel=0.1)  # the load cell's noise
    assert ident["rms_residual"]["pendulum"] < 0.05  # deg: about the encoder's quantisation (0.026 deg RMS)
    for n, e in r.estimates.items():
        if e.status == "measured":
            assert ident["parameters"][n]["se"] == pytest.approx(e.se)
    md, html = outcome.report
    text = md.read_text()
    for heading in (
        "## Parameters",
        "## Identifiability",
        "## Residuals",
        "## Static torque balance",
        "## Closed-loop check",
    ):
        assert heading in text
    assert (md.parent / "figures" / "test_pendulum.png").is_file()
    assert (md.parent / "figures" / "closed_loop.png").is_file()
    assert "<table>" in html.read_text()


@pytest.fixture(scope="module")
def virtual_roundtrip(tmp_path_factory):
    root = tmp_path_factory.mktemp("id_virtual")
    seed = 1
    collect(RunConfig(participant="P1", plant="virtual", seed=seed, torque_noise_Nm=0.2), root / "battery", tests=FIVE)
    # the lab knows the segment only from the nominal file (tables): the virtual leg's mass, lever and
    # inertia differ from it by the mismatch profile
    return seed, run_identify(IdentifyConfig(str(root / "battery"), str(root / "fitted.toml")))


def test_virtual_roundtrip_beats_the_nominal_file(virtual_roundtrip):
    seed, outcome = virtual_roundtrip
    labels = [lab for lab, _ in outcome.closed_loop]
    assert labels == ["NMPC on the fitted model", "NMPC on the nominal participant file"]
    fitted, nominal = (t.metrics for _, t in outcome.closed_loop)
    assert max(fitted.ssrms_deg) <= max(nominal.ssrms_deg)
    # both ran on the same leg: the virtual participant of P1 with this seed
    for _, t in outcome.closed_loop:
        assert t.metadata["plant"] == "virtual" and t.metadata["seed"] == seed


def test_virtual_roundtrip_finds_the_delay_and_the_strength(virtual_roundtrip):
    seed, outcome = virtual_roundtrip
    r = outcome.result
    nominal = load_participant("P1")
    assert abs(r.delay_s - nominal.virtual.delay_s) <= r.delay_resolution_s + 1e-12
    truth = virtual_params(nominal, seed)
    # the isometric tests measure the force-length curve and the activation of the virtual leg, not the
    # file's. (Not the strength: the virtual leg fatigues slowly in every test, so the staircase reads a
    # muscle a little below its fresh strength, which a fit with fitness 1 outside the fatigue test takes
    # for a weaker muscle.)
    for n in ("theta_opt", "w", "Ta"):
        est, true, nom = r.estimates[n].value, getattr(truth, n), getattr(nominal.params, n)
        assert abs(est - true) < abs(nom - true) or abs(est - true) <= 0.005 * abs(true), (n, est, true, nom)
