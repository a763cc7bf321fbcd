"""Participant files: built-ins, user files and the errors for bad ones."""

import json
import re
import subprocess
import sys
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from fesmpc.model import ParticipantFileError, list_participants, load_participant

P1_TEXT = (resources.files("fesmpc.model") / "data" / "P1.toml").read_text()


def _write(tmp_path: Path, text: str, name: str = "X.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_builtins_have_spec_table(participant):
    spec = {
        "P1": dict(J=0.35, m=4.5, l=0.25, k1=2.626, k2=2.0, k3=1.05, B1=0.5, B3=3.5042, Fmax=1161.4, w=1.05, Ta=0.16),
        "P2": dict(J=0.41, m=5.3, l=0.26, k1=12.0, k2=2.2, k3=1.10, B1=0.6, B3=3.6, Fmax=1370.5, w=1.00, Ta=0.15),
        "P3": dict(J=0.29, m=3.9, l=0.24, k1=8.0, k2=1.8, k3=1.00, B1=0.4, B3=2.6, Fmax=987.2, w=1.10, Ta=0.18),
    }[participant.name]
    for k, v in spec.items():
        assert getattr(participant.params, k) == v, k
    theta_opt = {"P1": 65, "P2": 60, "P3": 70}[participant.name]
    assert np.rad2deg(participant.params.theta_opt) == pytest.approx(theta_opt)
    shared = dict(B2=5.0, r0=0.040, r1=0.012, r2=-0.010, c1=0.3, c2=2.0)
    for k, v in shared.items():
        assert getattr(participant.params, k) == v
    current = {"P1": (15, 70), "P2": (18, 75), "P3": (12, 65)}[participant.name]
    assert (participant.stimulation.I_thr_mA, participant.stimulation.I_sat_mA) == current
    assert np.array_equal(participant.Q, np.diag([10.0, 5.0, 1.0])) and participant.R == 1.0


def test_current_mapping(p1):
    assert p1.current_mA(0.0) == 0.0
    assert p1.current_mA(1.0) == 70.0
    assert p1.current_mA(0.5) == pytest.approx(42.5)


def test_user_file_by_path_and_folder(tmp_path, monkeypatch):
    path = _write(tmp_path, P1_TEXT.replace('name = "P1"', 'name = "Anna"'), "Anna.toml")
    assert load_participant(str(path)).name == "Anna"
    monkeypatch.setenv("FESMPC_PARTICIPANTS", str(tmp_path))
    assert load_participant("Anna").source == str(path)
    assert [p.name for p in list_participants()] == ["P1", "P2", "P3", "Anna"]


def test_unknown_participant():
    with pytest.raises(ParticipantFileError, match=r"unknown participant 'P9'.*P1, P2, P3"):
        load_participant("P9")


BAD_CASES = [
    # (edit of P1's text, expected fragments of the message)
    (lambda t: t.replace("J = 0.35", ""), ["field `model.J`", "missing required field"]),
    (lambda t: t.replace("J = 0.35", 'J = "heavy"'), ["field `model.J`", "valid number", "'heavy'"]),
    (lambda t: t.replace("m = 4.5", "m = -4.5"), ["field `model.m`", "must be in [0.5, 20] kg", "-4.5"]),
    (lambda t: t.replace("Ta = 0.16", "Ta = 0.0"), ["field `model.Ta`", "must be in [0.005, 2] s"]),
    (
        lambda t: t.replace("Q = [10.0, 5.0, 1.0]", "Q = [10.0, -5.0, 1.0]"),
        ["field `weights.Q`", "positive semidefinite"],
    ),
    (lambda t: t.replace("R = 1.0", "R = 0.0"), ["field `weights.R`", "must be in (0, 1e+06]"]),
    (
        lambda t: t.replace("I_sat_mA = 70.0", "I_sat_mA = 10.0"),
        ["field `stimulation`", "I_sat_mA must be greater than I_thr_mA"],
    ),
    (lambda t: t.replace("w = 1.05", "w = 1.05\nwidth = 3"), ["field `model.width`", "unknown key"]),
    (lambda t: t + "\n[extras]\nx = 1\n", ["field `extras`", "unknown key"]),
]


@pytest.mark.parametrize("edit, fragments", BAD_CASES)
def test_bad_file_messages(tmp_path, edit, fragments):
    path = _write(tmp_path, edit(P1_TEXT))
    with pytest.raises(ParticipantFileError) as info:
        load_participant(str(path))
    msg = str(info.value)
    assert str(path) in msg
    for frag in fragments:
        assert frag in msg, (frag, msg)


def test_not_toml(tmp_path):
    path = _write(tmp_path, "name = \n")
    with pytest.raises(ParticipantFileError, match="is not valid TOML"):
        load_participant(str(path))


def test_missing_file(tmp_path):
    with pytest.raises(ParticipantFileError, match="does not exist"):
        load_participant(str(tmp_path / "nope.toml"))


def _cli(*args, env=None):
    return subprocess.run([sys.executable, "-m", "fesmpc.cli", *args], capture_output=True, text=True, env=env)


def test_cli_bad_file_exit_code_and_no_traceback(tmp_path):
    path = _write(tmp_path, P1_TEXT.replace("m = 4.5", "m = -1"))
    r = _cli("linearize", "--participant", str(path))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert "field `model.m`" in r.stderr and str(path) in r.stderr


def test_cli_unreachable_angle():
    r = _cli("linearize", "--angle", "120")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "cannot hold 120.000 deg" in r.stderr and "reachable range" in r.stderr


def test_cli_linearize_json():
    r = _cli("linearize", "--participant", "P1", "--angle", "40", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert set(d) >= {"a_eq", "u_eq", "A", "B", "P"}
    assert d["a_eq"] == pytest.approx(0.2042, abs=1e-4)
    assert np.asarray(d["A"])[1, 2] == pytest.approx(-121.46, rel=1e-3)
    assert np.asarray(d["P"])[0, 0] == pytest.approx(7.22, abs=5e-3)


def test_cli_participants_json(tmp_path):
    import os

    _write(tmp_path, P1_TEXT.replace('name = "P1"', 'name = "Ben"'), "Ben.toml")
    r = _cli("participants", "--json", env={**os.environ, "FESMPC_PARTICIPANTS": str(tmp_path)})
    assert r.returncode == 0, r.stderr
    assert [p["name"] for p in json.loads(r.stdout)] == ["P1", "P2", "P3", "Ben"]


def test_cli_help_and_version_do_not_import_numba():
    code = (
        "import sys, contextlib, io\n"
        "from fesmpc.cli import main\n"
        "for a in (['--help'], ['--version']):\n"
        "    with contextlib.suppress(SystemExit), contextlib.redirect_stdout(io.StringIO()):\n"
        "        main(a)\n"
        "print('numba' in sys.modules)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.stdout.strip() == "False", r.stderr


def test_builtin_files_are_valid_toml():
    for name in ("P1", "P2", "P3"):
        data = tomllib.loads((resources.files("fesmpc.model") / "data" / f"{name}.toml").read_text())
        assert data["name"] == name


def _float_fields():
    """Every number of a participant file: (section, field) of the schema's float fields."""
    from fesmpc.model import participants as pf

    sections = {
        "model": pf._ModelSection,
        "stimulation": pf._StimulationSection,
        "weights": pf._WeightsSection,
        "fatigue": pf._FatigueSection,
        "pid": pf._PIDSection,
        "virtual": pf._VirtualSection,
    }
    out = []
    for section, schema in sections.items():
        for name, info in schema.model_fields.items():
            if info.annotation in (float, float | None):
                out.append((section, name))
    return out


@pytest.mark.parametrize(("section", "field"), _float_fields(), ids=lambda v: str(v))
@pytest.mark.parametrize("value", [1e308, -1e308])
def test_every_number_out_of_its_plausible_range_is_refused_naming_the_range(tmp_path, section, field, value):
    import tomli_w

    data = tomllib.loads(resources.files("fesmpc.model").joinpath("data/P1.toml").read_text())
    data.setdefault(section, {})[field] = value
    path = tmp_path / "X.toml"
    path.write_text(tomli_w.dumps(data))
    with pytest.raises(ParticipantFileError) as err:
        load_participant(path)
    msg = str(err.value)
    assert f"field `{section}.{field}`" in msg
    # the allowed range, with its ends, is in the message (a bound pydantic states alone, for the angles and
    # fractions whose range is their definition, is one end of it)
    assert re.search(r"must be in [\[(]-?[\d.e+-]+, -?[\d.e+-]+[\])]", msg) or re.search(
        r"greater than|less than", msg
    ), msg


@pytest.mark.parametrize(
    ("field", "value", "fragment"),
    [
        ("I_sat_mA", 1e308, "must be in (0, 150] mA (the currents surface stimulators deliver"),
        ("I_thr_mA", 500.0, "must be in (0, 150] mA"),
    ],
)
def test_a_current_beyond_what_stimulators_deliver_is_refused(tmp_path, field, value, fragment):
    import tomli_w

    data = tomllib.loads(resources.files("fesmpc.model").joinpath("data/P1.toml").read_text())
    data["stimulation"][field] = value
    path = tmp_path / "X.toml"
    path.write_text(tomli_w.dumps(data))
    with pytest.raises(ParticipantFileError, match=re.escape(fragment)):
        load_participant(path)


def test_the_plausible_ranges_hold_every_built_in_participant_and_the_identification_bounds():
    from fesmpc.identification.fit import BOUNDS
    from fesmpc.model import participants as pf

    for name in ("P1", "P2", "P3"):
        load_participant(name)  # inside every range
    # what `fesmpc identify` can fit, it can write: each fitted parameter's bounds lie within the file's range
    files = {"theta_opt": None, "mu_min": None, "T_fat": ("fatigue", "T_fat_s"), "T_rec": ("fatigue", "T_rec_s")}
    for p, (lo, hi) in BOUNDS.items():
        where = files.get(p, ("model", p))
        if where is None:
            continue
        schema = pf._ModelSection if where[0] == "model" else pf._FatigueSection
        data = tomllib.loads(resources.files("fesmpc.model").joinpath("data/P1.toml").read_text())
        for v in (lo, hi):
            section = dict(data[where[0]], **{where[1]: v})
            schema.model_validate(section)  # no error
