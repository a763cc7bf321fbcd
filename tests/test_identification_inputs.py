"""Inputs of the identification: the protocol files of its tests, running them on the simulated leg, the
battery's trial folders (load_battery's checks), the anthropometric segment inputs, and the command line's
argument errors (which must fail before any fitting).

Expected numbers are computed here from the documented definitions (staircase levels, the random schedule's
current range, Winter's fractions), not taken from the package.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from fesmpc.cli import main
from fesmpc.errors import InputError
from fesmpc.experiments.protocols import ProtocolFileError, load_protocol
from fesmpc.experiments.run import RunConfig, run
from fesmpc.identification import BatteryDataError, SegmentInputs, load_battery, winter_segment
from fesmpc.identification.battery import collect
from fesmpc.model import load_participant

DT = 0.01
P1_LIMIT_MA = 70.0  # load_participant("P1").stimulation.I_max_mA
P1_THRESHOLD_MA = 15.0
P1_REST_DEG = 89.7  # P1's passive rest angle (to 0.1 deg)
SLEW_PER_SAMPLE_MA = 50.0 * DT * P1_LIMIT_MA  # supervisor: u rises at most 50/s, u = I / I_max_mA
REQUIRED = ("pendulum", "recruitment", "force_angle", "activation", "dynamic")


@pytest.fixture(scope="module")
def P1():
    return load_participant("P1")


def _write(folder: Path, name: str, text: str) -> Path:
    path = folder / name
    path.write_text(text)
    return path


def _level_schedule(n: int, steps: list[tuple[float, float]]) -> np.ndarray:
    """Piecewise-constant current (0 before the first step), one value per 10 ms sample, from the file's
    ``current_mA = [[t_s, mA], ...]``."""
    out = np.zeros(n)
    for t0, c in steps:
        out[int(round(t0 / DT)) :] = c
    return out


# ============================================================================ 1. protocol files
_HEAD = 'name = "t"\ntest = "{test}"\n'

INVALID_FILES = {
    "locked without angle": (
        "recruitment",
        '[[phase]]\nsetup = "locked"\nduration_s = 2.0\n',
        ["phase.0.angle_deg", "required", "locked"],
    ),
    "release without angle": (
        "pendulum",
        '[[phase]]\nsetup = "release"\nduration_s = 2.0\n',
        ["phase.0.angle_deg", "required", "release"],
    ),
    "angle with a free leg": (
        "dynamic",
        '[[phase]]\nsetup = "free"\nangle_deg = 30.0\nduration_s = 2.0\n',
        ["phase.0.angle_deg", "free"],
    ),
    "two schedules": (
        "recruitment",
        '[[phase]]\nsetup = "locked"\nangle_deg = 40.0\nduration_s = 2.0\ncurrent_mA = [[0.5, 10.0]]\n'
        "random = { low_u = 0.1, high_u = 0.4, min_hold_s = 0.2, max_hold_s = 0.5 }\n",
        ["phase.0", "`random`", "one stimulation schedule", "current_mA and random"],
    ),
    "duration with a staircase": (
        "recruitment",
        '[[phase]]\nsetup = "locked"\nangle_deg = 40.0\nduration_s = 2.0\n'
        "staircase = { first_mA = 4.0, step_mA = 4.0, on_s = 1.0, rest_s = 1.0 }\n",
        ["phase.0", "`duration_s`", "staircase"],
    ),
    "missing duration": (
        "recruitment",
        '[[phase]]\nsetup = "locked"\nangle_deg = 40.0\ncurrent_mA = [[0.5, 10.0]]\n',
        ["phase.0.duration_s", "required"],
    ),
    "decreasing current_mA times": (
        "recruitment",
        '[[phase]]\nsetup = "locked"\nangle_deg = 40.0\nduration_s = 3.0\ncurrent_mA = [[1.0, 10.0], [0.5, 20.0]]\n',
        ["phase.0.current_mA", "entry 1", "increase", "[0, 3.0)", "got 0.5"],
    ),
    "current_mA time past the phase": (
        "recruitment",
        '[[phase]]\nsetup = "locked"\nangle_deg = 40.0\nduration_s = 3.0\ncurrent_mA = [[3.0, 10.0]]\n',
        ["phase.0.current_mA", "entry 0", "[0, 3.0)", "got 3.0"],
    ),
    "current above 150 mA": (
        "recruitment",
        '[[phase]]\nsetup = "locked"\nangle_deg = 40.0\nduration_s = 3.0\ncurrent_mA = [[0.5, 10.0], [1.0, 151.0]]\n',
        ["phase.0.current_mA", "entry 1", "[0, 150] mA", "got 151.0"],
    ),
    "current_mA entry not a pair": (
        "recruitment",
        '[[phase]]\nsetup = "locked"\nangle_deg = 40.0\nduration_s = 3.0\ncurrent_mA = [[0.5, 10.0, 3.0]]\n',
        ["phase.0.current_mA", "entry 0", "pair"],
    ),
    "recruitment without a locked phase": (
        "recruitment",
        '[[phase]]\nsetup = "free"\nduration_s = 3.0\n',
        ["`phase`", "recruitment", "locked phase"],
    ),
    "force_angle without a locked phase": (
        "force_angle",
        '[[phase]]\nsetup = "release"\nangle_deg = 20.0\nduration_s = 3.0\n',
        ["`phase`", "force_angle", "locked phase"],
    ),
    "pendulum with a locked phase": (
        "pendulum",
        '[[phase]]\nsetup = "release"\nangle_deg = 10.0\nduration_s = 3.0\n'
        '[[phase]]\nsetup = "locked"\nangle_deg = 40.0\nduration_s = 3.0\n',
        ["`phase`", "pendulum", "none of its phases may be locked"],
    ),
    "pendulum without a release": (
        "pendulum",
        '[[phase]]\nsetup = "free"\nduration_s = 3.0\n',
        ["`phase`", "pendulum", "release"],
    ),
    "random low_u equal to high_u": (
        "dynamic",
        '[[phase]]\nsetup = "free"\nduration_s = 3.0\n'
        "random = { low_u = 0.4, high_u = 0.4, min_hold_s = 0.2, max_hold_s = 0.5 }\n",
        ["phase.0.random.low_u", "below high_u", "low_u=0.4", "high_u=0.4"],
    ),
    "random low_u above high_u": (
        "dynamic",
        '[[phase]]\nsetup = "free"\nduration_s = 3.0\n'
        "random = { low_u = 0.5, high_u = 0.3, min_hold_s = 0.2, max_hold_s = 0.5 }\n",
        ["phase.0.random.low_u", "below high_u"],
    ),
    "random min_hold_s above max_hold_s": (
        "dynamic",
        '[[phase]]\nsetup = "free"\nduration_s = 3.0\n'
        "random = { low_u = 0.1, high_u = 0.3, min_hold_s = 0.6, max_hold_s = 0.5 }\n",
        ["phase.0.random.min_hold_s", "max_hold_s"],
    ),
    "random starting after the phase": (
        "dynamic",
        '[[phase]]\nsetup = "free"\nduration_s = 3.0\n'
        "random = { start_s = 3.0, low_u = 0.1, high_u = 0.3, min_hold_s = 0.2, max_hold_s = 0.5 }\n",
        ["phase.0", "random.start_s", "not inside the phase"],
    ),
    "staircase top above 150 mA": (
        "recruitment",
        '[[phase]]\nsetup = "locked"\nangle_deg = 40.0\n'
        "staircase = { first_mA = 4.0, step_mA = 4.0, top_mA = 200.0, on_s = 1.0, rest_s = 1.0 }\n",
        ["phase.0.staircase.top_mA", "150", "200.0"],
    ),
    "staircase step of 0": (
        "recruitment",
        '[[phase]]\nsetup = "locked"\nangle_deg = 40.0\n'
        "staircase = { first_mA = 4.0, step_mA = 0.0, on_s = 1.0, rest_s = 1.0 }\n",
        ["phase.0.staircase.step_mA", "greater than 0"],
    ),
    "angle above the safe 115 deg": (
        "recruitment",
        '[[phase]]\nsetup = "locked"\nangle_deg = 130.0\nduration_s = 2.0\n',
        ["phase.0.angle_deg", "115"],
    ),
    "unknown setup": (
        "recruitment",
        '[[phase]]\nsetup = "clamped"\nangle_deg = 40.0\nduration_s = 2.0\n',
        ["phase.0.setup", "locked", "release", "free"],
    ),
    "unknown test": (
        "stiffness",
        '[[phase]]\nsetup = "locked"\nangle_deg = 40.0\nduration_s = 2.0\n',
        ["`test`", "pendulum", "fatigue"],
    ),
}


@pytest.mark.parametrize("case", list(INVALID_FILES), ids=list(INVALID_FILES))
def test_invalid_identification_file_names_file_and_field(tmp_path, case):
    test, body, expected = INVALID_FILES[case]
    path = _write(tmp_path, "bad.toml", _HEAD.format(test=test) + body)
    with pytest.raises(ProtocolFileError) as err:
        load_protocol(path)
    msg = str(err.value)
    assert isinstance(err.value, ValueError)
    assert str(path) in msg
    for part in expected:
        assert part in msg, f"{part!r} not in message:\n{msg}"


def test_negative_current_time_is_refused(tmp_path):
    path = _write(
        tmp_path,
        "neg.toml",
        _HEAD.format(test="recruitment")
        + '[[phase]]\nsetup = "locked"\nangle_deg = 40.0\nduration_s = 2.0\ncurrent_mA = [[-1.0, 10.0]]\n',
    )
    with pytest.raises(ProtocolFileError, match=r"current_mA.*entry 0"):
        load_protocol(path)


def _staircase_expected(start_s, levels, on_s, rest_s):
    parts = [np.zeros(int(round(start_s / DT)))]
    for c in levels:
        parts += [np.full(int(round(on_s / DT)), c), np.zeros(int(round(rest_s / DT)))]
    return np.concatenate(parts)


def test_builtin_recruitment_staircase_goes_to_the_participant_limit(P1):
    proto = load_protocol("id-recruitment")
    assert proto.test == "recruitment" and proto.locked
    (phase,) = proto.phases
    assert phase.setup == "locked" and phase.angle == pytest.approx(math.radians(40.0))
    assert phase.duration_s is None
    # first 4 mA, steps of 4 mA below the limit, then the limit itself: 4, 8, ..., 68, 70
    levels = [4.0 * k for k in range(1, 18)] + [P1_LIMIT_MA]
    assert P1.stimulation.I_max_mA == P1_LIMIT_MA
    expected = _staircase_expected(1.0, levels, 2.0, 2.0)
    got = phase.currents_mA(P1, DT)
    assert got.size == 100 + 18 * 400  # 1 s, then 18 levels of 2 s on and 2 s rest
    np.testing.assert_array_equal(got, expected)
    proto.check_for(P1)  # its top is the limit: accepted


def test_staircase_with_top_and_with_limit_on_the_grid(tmp_path, P1):
    path = _write(
        tmp_path,
        "st.toml",
        _HEAD.format(test="recruitment") + '[[phase]]\nsetup = "locked"\nangle_deg = 30.0\n'
        "staircase = { start_s = 0.5, first_mA = 4.0, step_mA = 8.0, top_mA = 30.0, on_s = 0.5, rest_s = 0.25 }\n"
        '[[phase]]\nsetup = "locked"\nangle_deg = 60.0\n'
        "staircase = { first_mA = 10.0, step_mA = 15.0, on_s = 0.3, rest_s = 0.0 }\n",
    )
    proto = load_protocol(path)
    first, second = proto.currents_mA(P1, DT)
    # top given (not on the grid): 4, 12, 20, 28, then 30
    np.testing.assert_array_equal(first, _staircase_expected(0.5, [4.0, 12.0, 20.0, 28.0, 30.0], 0.5, 0.25))
    assert first.size == 50 + 5 * 75
    # default start 1 s, top = P1's limit 70, which is on the grid: 10, 25, 40, 55, 70 (70 once)
    np.testing.assert_array_equal(second, _staircase_expected(1.0, [10.0, 25.0, 40.0, 55.0, 70.0], 0.3, 0.0))
    assert np.count_nonzero(second == P1_LIMIT_MA) == 30


def test_staircase_default_top_follows_each_participant(tmp_path):
    path = _write(
        tmp_path,
        "st.toml",
        _HEAD.format(test="recruitment") + '[[phase]]\nsetup = "locked"\nangle_deg = 40.0\n'
        "staircase = { first_mA = 20.0, step_mA = 20.0, on_s = 0.1, rest_s = 0.1 }\n",
    )
    (phase,) = load_protocol(path).phases
    for name, limit in (("P1", 70.0), ("P2", 75.0), ("P3", 65.0)):
        part = load_participant(name)
        assert part.stimulation.I_max_mA == limit
        levels = [20.0, 40.0, 60.0, limit]
        np.testing.assert_array_equal(phase.currents_mA(part, DT), _staircase_expected(1.0, levels, 0.1, 0.1))


def test_staircase_starting_above_the_limit_is_refused(tmp_path, P1):
    path = _write(
        tmp_path,
        "st80.toml",
        _HEAD.format(test="recruitment") + '[[phase]]\nsetup = "locked"\nangle_deg = 40.0\n'
        "staircase = { first_mA = 80.0, step_mA = 5.0, on_s = 1.0, rest_s = 1.0 }\n",
    )
    proto = load_protocol(path)
    with pytest.raises(InputError, match=r"phase\[0\]"):
        proto.check_for(P1)


def test_staircase_top_below_first_is_refused(tmp_path):
    path = _write(
        tmp_path,
        "sttop.toml",
        _HEAD.format(test="recruitment") + '[[phase]]\nsetup = "locked"\nangle_deg = 40.0\n'
        "staircase = { first_mA = 30.0, step_mA = 5.0, top_mA = 20.0, on_s = 1.0, rest_s = 1.0 }\n",
    )
    with pytest.raises(ProtocolFileError, match=r"top_mA|first_mA"):
        load_protocol(path)


def _random_file(tmp_path, seed, name="rnd.toml"):
    return _write(
        tmp_path,
        name,
        _HEAD.format(test="dynamic") + '[[phase]]\nsetup = "free"\nduration_s = 6.0\n'
        f"random = {{ start_s = 1.0, low_u = 0.1, high_u = 0.4, min_hold_s = 0.2, max_hold_s = 0.5, seed = {seed} }}\n",
    )


def _runs(x):
    """(value, length) of the runs of equal consecutive values."""
    edges = np.flatnonzero(np.diff(x) != 0) + 1
    starts = np.concatenate([[0], edges])
    ends = np.concatenate([edges, [x.size]])
    return [(x[s], e - s) for s, e in zip(starts, ends)]


@pytest.mark.parametrize("name", ["P1", "P2"])
def test_random_schedule_is_seeded_and_within_the_participant_range(tmp_path, name):
    part = load_participant(name)
    s = part.stimulation
    lo = s.I_thr_mA + 0.1 * (s.I_sat_mA - s.I_thr_mA)  # I(u) = I_thr + u (I_sat - I_thr)
    hi = s.I_thr_mA + 0.4 * (s.I_sat_mA - s.I_thr_mA)
    (phase,) = load_protocol(_random_file(tmp_path, 3)).phases
    a = phase.currents_mA(part, DT)
    b = load_protocol(_random_file(tmp_path, 3, "again.toml")).phases[0].currents_mA(part, DT)
    other = load_protocol(_random_file(tmp_path, 4, "other.toml")).phases[0].currents_mA(part, DT)
    assert a.size == 600
    np.testing.assert_array_equal(a, b)  # the same seed: the same schedule
    assert not np.array_equal(a[100:], other[100:])  # another seed: another one
    assert np.all(a[:100] == 0.0)  # nothing before start_s
    body = a[100:]
    assert body.min() >= lo - 1e-9 and body.max() <= hi + 1e-9
    runs = _runs(body)
    assert len(runs) >= 10  # 5 s of holds of 0.2-0.5 s
    assert len({v for v, _ in runs}) == len(runs)  # levels drawn anew (continuous: no repeats)
    for _, length in runs[:-1]:  # the last hold is cut by the end of the phase
        assert 20 <= length <= 50
    assert runs[-1][1] <= 50
    assert body.max() - body.min() > 0.5 * (hi - lo)  # spread over the range, not one level


def test_check_for_refuses_a_current_above_the_limit_naming_the_phase(tmp_path, P1):
    path = _write(
        tmp_path,
        "over.toml",
        _HEAD.format(test="force_angle")
        + '[[phase]]\nsetup = "locked"\nangle_deg = 40.0\nduration_s = 2.0\ncurrent_mA = [[0.5, 70.0]]\n'
        '[[phase]]\nsetup = "locked"\nangle_deg = 60.0\nduration_s = 2.0\ncurrent_mA = [[0.5, 74.0]]\n',
    )
    proto = load_protocol(path)
    with pytest.raises(InputError) as err:
        proto.check_for(P1)
    msg = str(err.value)
    assert "phase[1]" in msg and "phase[0]" not in msg  # exactly the limit (70 mA) is allowed
    assert "74 mA" in msg and "I_max_mA = 70 mA" in msg and str(path) in msg
    # running it is refused the same way, before anything is stimulated
    with pytest.raises(InputError, match=r"phase\[1\]"):
        run(RunConfig(protocol=str(path), participant="P1"))
    # a participant with a higher limit (P2: 75 mA) may run it
    proto.check_for(load_participant("P2"))


def test_check_for_refuses_a_staircase_top_above_the_limit(tmp_path, P1):
    path = _write(
        tmp_path,
        "st90.toml",
        _HEAD.format(test="recruitment") + '[[phase]]\nsetup = "locked"\nangle_deg = 40.0\n'
        "staircase = { first_mA = 10.0, step_mA = 20.0, top_mA = 90.0, on_s = 0.5, rest_s = 0.5 }\n",
    )
    with pytest.raises(InputError, match=r"phase\[0\].*90 mA.*70 mA"):
        load_protocol(path).check_for(P1)


def test_random_levels_near_saturation_stay_within_the_limit(tmp_path, P1):
    # u in [0.9, 1.0]: I(u) in [15 + 0.9 * 55, 70] mA for P1, whose saturation current is its limit
    path = _write(
        tmp_path,
        "rnd.toml",
        _HEAD.format(test="dynamic") + '[[phase]]\nsetup = "free"\nduration_s = 5.0\n'
        "random = { low_u = 0.9, high_u = 1.0, min_hold_s = 0.2, max_hold_s = 0.3, seed = 1 }\n",
    )
    proto = load_protocol(path)
    proto.check_for(P1)
    currents = proto.phases[0].currents_mA(P1, DT)
    assert currents.max() <= P1_LIMIT_MA + 1e-9 and currents.min() >= 15.0 + 0.9 * 55.0 - 1e-9


# ============================================================================ 2. running a test
_RUN_FILE = """\
name = "t-locked-free-release"
test = "recruitment"

[[phase]]
setup = "locked"
angle_deg = 40.0
duration_s = 4.0
current_mA = [[1.5, 10.0], [2.0, 60.0], [3.0, 0.0]]

[[phase]]
setup = "free"
duration_s = 1.0

[[phase]]
setup = "release"
angle_deg = 20.0
duration_s = 5.0
"""
_RUN_STEPS = [(1.5, 10.0), (2.0, 60.0), (3.0, 0.0)]
_RUN_PHASES = [("locked", 40.0, 0.0, 4.0), ("free", None, 4.0, 5.0), ("release", 20.0, 5.0, 10.0)]

_STAIR_FILE = """\
name = "t-stair"
test = "recruitment"

[[phase]]
setup = "locked"
angle_deg = 40.0
staircase = { start_s = 0.5, first_mA = 20.0, step_mA = 20.0, on_s = 0.3, rest_s = 0.2 }
"""

NOISE_NM = 0.5


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("idrun")
    path = str(_write(d, "run.toml", _RUN_FILE))
    stair = str(_write(d, "stair.toml", _STAIR_FILE))
    return {
        "path": path,
        "clean": run(RunConfig(protocol=path, participant="P1", plant="exact")),
        "noisy": run(RunConfig(protocol=path, participant="P1", plant="exact", torque_noise_Nm=NOISE_NM)),
        "encoder": run(RunConfig(protocol=path, participant="P1", plant="exact", encoder_counts=360)),
        "stair": run(RunConfig(protocol=stair, participant="P1", plant="exact")),
    }


def test_run_metadata_phase_bounds_match_the_schedule(runs):
    r = runs["clean"]
    ident = r.metadata["identification"]
    assert ident["test"] == "recruitment"
    assert r.metadata["controller"] == "open-loop"
    assert len(ident["phases"]) == 3
    for i, (b, (setup, angle, t0, t1)) in enumerate(zip(ident["phases"], _RUN_PHASES)):
        assert b["index"] == i and b["setup"] == setup
        assert (b["angle_deg"] is None) if angle is None else b["angle_deg"] == pytest.approx(angle)
        assert b["start_s"] == pytest.approx(t0) and b["end_s"] == pytest.approx(t1)
    s = r.series
    assert len(s) == 1000
    np.testing.assert_allclose(s.t, np.arange(1000) * DT, atol=1e-9)
    assert r.metadata["stop_reason"] == "completed"


def test_run_staircase_phase_bounds_follow_the_staircase(runs):
    r = runs["stair"]
    (b,) = r.metadata["identification"]["phases"]
    # 0.5 s, then levels 20, 40, 60 and the limit 70, each 0.3 s on and 0.2 s off
    assert b["start_s"] == 0.0 and b["end_s"] == pytest.approx(0.5 + 4 * 0.5)
    assert len(r.series) == 250


def test_locked_phase_holds_the_angle_with_torque_only_above_threshold(runs):
    s = runs["clean"].series
    locked = slice(0, 400)
    np.testing.assert_allclose(np.degrees(s.theta[locked]), 40.0, atol=1e-9)
    # below the threshold (nothing, then 10 mA < 15 mA): no torque at all on the exact leg
    assert np.all(s.current_mA[150:200] == 10.0) and 10.0 < P1_THRESHOLD_MA
    assert np.all(np.abs(s.torque[0:200]) < 1e-12)
    # 60 mA: a positive extension torque, rising while the muscle activates
    active = s.torque[205:300]
    assert np.all(active > 0.0)
    assert s.torque[299] > 5.0 and s.torque[299] > s.torque[210]
    # after the current stops the torque decays (activation dynamics), toward zero
    assert s.torque[399] < 0.2 * s.torque[299]


def test_torque_noise_sets_the_spread_of_the_locked_torque(runs):
    clean, noisy = runs["clean"].series, runs["noisy"].series
    relaxed = slice(0, 200)  # locked, below threshold
    assert np.std(clean.torque[relaxed]) == 0.0
    sd = np.std(noisy.torque[relaxed], ddof=1)
    assert sd == pytest.approx(NOISE_NM, rel=0.2)  # 200 samples: the estimate is within ~5 % (1 sd)
    assert abs(np.mean(noisy.torque[relaxed])) < 4 * NOISE_NM / math.sqrt(200)
    # the noise is the load cell's: none on the angle, and none while the arm is free
    np.testing.assert_array_equal(noisy.theta, clean.theta)
    np.testing.assert_array_equal(noisy.torque[400:], clean.torque[400:])
    assert runs["noisy"].metadata["identification"]["sensors"]["torque_noise_Nm"] == NOISE_NM


def test_free_phase_after_a_lock_starts_lowered_and_release_falls_to_rest(runs):
    s = runs["clean"].series
    theta = np.degrees(s.theta)
    # free after a locked phase: the experimenter lowers the leg to its rest angle (where the activation
    # left from the lock then lifts it by a few hundredths of a degree)
    assert theta[400] == pytest.approx(P1_REST_DEG, abs=0.01)
    np.testing.assert_allclose(theta[400:500], P1_REST_DEG, atol=0.2)
    # released at 20 deg: starts there, flexes (falls) toward the rest angle
    assert theta[500] == pytest.approx(20.0, abs=1e-9)
    assert theta[550] > 30.0
    assert theta[-1] == pytest.approx(P1_REST_DEG, abs=0.5)
    assert np.all(theta[500:] <= P1_REST_DEG + 2.0)
    assert np.all(np.diff(theta[500:560]) > 0)  # the drop itself is a fall, not a rise


def test_recorded_current_equals_the_schedule(runs):
    s = runs["clean"].series
    expected = np.concatenate([_level_schedule(400, _RUN_STEPS), np.zeros(600)])
    # the rise 10 -> 60 mA (u 0.14 -> 0.86) is slew-limited for one sample to 10 + 35 mA
    assert expected[199] == 10.0 and expected[200] == 60.0
    assert 10.0 < s.current_mA[200] <= 10.0 + SLEW_PER_SAMPLE_MA + 1e-9
    settled = np.ones(1000, bool)
    settled[200:202] = False
    np.testing.assert_allclose(s.current_mA[settled], expected[settled], atol=1e-9)
    np.testing.assert_allclose(s.u, s.current_mA / P1_LIMIT_MA, atol=1e-12)  # u = I / I_max_mA


def test_recorded_staircase_current_equals_the_levels(runs):
    s = runs["stair"].series
    expected = _staircase_expected(0.5, [20.0, 40.0, 60.0, 70.0], 0.3, 0.2)
    assert expected.size == len(s)
    rises = np.flatnonzero(np.diff(np.concatenate([[0.0], expected])) > 0)  # first sample of each level
    for k in rises:
        assert s.current_mA[k] <= SLEW_PER_SAMPLE_MA + 1e-9  # from 0: at most 35 mA in the first sample
        assert s.current_mA[k] == pytest.approx(min(expected[k], SLEW_PER_SAMPLE_MA))
    settled = np.ones(expected.size, bool)
    settled[rises] = False
    np.testing.assert_allclose(s.current_mA[settled], expected[settled], atol=1e-9)
    assert s.current_mA.max() == P1_LIMIT_MA


def test_encoder_counts_quantise_the_measured_angle(runs):
    r = runs["encoder"]
    q = 2 * math.pi / 360  # one count: 1 deg
    theta = r.series.theta
    ideal = runs["clean"].series.theta  # the same open-loop run with the exact plant's ideal sensor
    np.testing.assert_allclose(theta, np.round(ideal / q) * q, atol=1e-12)
    assert np.max(np.abs(theta - ideal)) <= q / 2 + 1e-12
    assert np.max(np.abs(theta - ideal)) > 0.25 * q  # it did quantise (the ideal angle is not on the grid)
    assert r.metadata["identification"]["sensors"]["encoder_counts"] == 360


def test_identification_on_a_udp_rig_is_refused(runs):
    cfg = RunConfig(protocol=runs["path"], participant="P1", rig="udp://127.0.0.1:9")
    with pytest.raises(InputError, match="UDP rig"):
        run(cfg)
    with pytest.raises(InputError, match="UDP rig"):
        run(RunConfig(protocol="id-pendulum", participant="P1", rig="udp://127.0.0.1:9"))


@pytest.mark.parametrize("counts", [8, 15, 0, -1, 1000.0, True])
def test_encoder_counts_below_16_or_not_an_integer_are_refused(counts):
    with pytest.raises(InputError, match=r"`encoder_counts` must be an integer >= 16"):
        RunConfig(encoder_counts=counts)


def test_torque_noise_out_of_range_is_refused():
    with pytest.raises(InputError, match=r"`torque_noise_Nm` must be in \[0, 20\] N m"):
        RunConfig(torque_noise_Nm=25.0)
    with pytest.raises(InputError, match=r"`torque_noise_Nm`"):
        RunConfig(torque_noise_Nm=-0.1)


def test_sensor_options_with_a_closed_loop_protocol_are_refused_when_run():
    with pytest.raises(InputError, match="identification tests only"):
        run(RunConfig(protocol="regulation", participant="P1", encoder_counts=1000))
    with pytest.raises(InputError, match="identification tests only"):
        run(RunConfig(protocol="regulation", participant="P1", torque_noise_Nm=0.5))


# ============================================================================ 3. battery data
@pytest.fixture(scope="module")
def battery(tmp_path_factory):
    out = tmp_path_factory.mktemp("battery") / "bat"
    results = collect(RunConfig(participant="P1", plant="exact"), out, tests=REQUIRED)
    return out, {t: len(r.series) for t, r in results.items()}


@pytest.fixture
def copy(battery, tmp_path):
    dst = tmp_path / "bat"
    shutil.copytree(battery[0], dst)
    return dst


def _edit_csv(path: Path, edit) -> None:
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    rows = edit(rows[0], rows[1:])
    with open(path, "w", newline="") as fh:
        csv.writer(fh).writerows(rows)


def _set_column(path: Path, column: str, value: str, rows_idx=None) -> None:
    def edit(header, data):
        j = header.index(column)
        for i in range(len(data)) if rows_idx is None else rows_idx:
            data[i][j] = value
        return [header] + data

    _edit_csv(path, edit)


def test_valid_battery_loads_with_its_tests_and_samples(battery):
    folder, lengths = battery
    b = load_battery(folder)
    assert set(b.tests) == set(REQUIRED)
    assert b.folder == folder
    for test in REQUIRED:
        td = b[test]
        assert td.test == test and td.source == folder / test
        assert td.n_samples == lengths[test]
        assert td.dt == pytest.approx(DT, rel=1e-6)
    # the built-in protocols' lengths, computed from their files
    assert lengths == {
        "pendulum": 4 * 800,
        "recruitment": 100 + 18 * 400,
        "force_angle": 4 * 600,
        "activation": 1300,
        "dynamic": 3200,
    }
    assert [len(p) for p in b["force_angle"].phases] == [600] * 4
    assert [math.degrees(p.angle) for p in b["force_angle"].phases] == pytest.approx([20.0, 40.0, 60.0, 80.0])
    assert all(p.setup == "release" for p in b["pendulum"].phases)
    assert b["recruitment"].top_mA == P1_LIMIT_MA
    assert b["pendulum"].top_mA == 0.0
    assert b.metadata["participant"] == "P1" and b.metadata["plant"] == "exact"


def test_missing_test_is_named(copy):
    shutil.rmtree(copy / "dynamic")
    with pytest.raises(BatteryDataError) as err:
        load_battery(copy)
    msg = str(err.value)
    assert isinstance(err.value, InputError)
    assert str(copy) in msg and "dynamic missing" in msg
    assert "found: activation, force_angle, pendulum, recruitment" in msg


def test_recruitment_without_torque_channel_is_refused(copy):
    csv_path = copy / "recruitment" / "timeseries.csv"
    _set_column(csv_path, "torque_Nm", "nan")
    with pytest.raises(BatteryDataError) as err:
        load_battery(copy)
    msg = str(err.value)
    assert str(csv_path) in msg
    assert "phase 0 is isometric" in msg and "torque channel" in msg and "torque_Nm" in msg


def test_a_short_run_of_nan_torque_in_a_locked_phase_is_interpolated_and_flagged(copy):
    csv_path = copy / "force_angle" / "timeseries.csv"
    clean = load_battery(copy)["force_angle"].phases[1].torque.copy()
    _set_column(csv_path, "torque_Nm", "nan", [700, 800, 801, 802])  # phase 1 (6-12 s): t = 7 s, 8-8.02 s
    b = load_battery(copy)
    torque = b["force_angle"].phases[1].torque
    assert np.all(np.isfinite(torque))
    # linear between the readings either side (the phase starts at sample 600)
    assert torque[100] == pytest.approx((clean[99] + clean[101]) / 2)
    assert torque[201] == pytest.approx(clean[199] + (clean[203] - clean[199]) * 2 / 4)
    assert np.array_equal(np.delete(torque, [100, 200, 201, 202]), np.delete(clean, [100, 200, 201, 202]))
    assert b.repairs == ["force_angle, phase 1: 4 NaN torque sample(s) interpolated (at 7 s, 8-8.02 s)"]


def test_a_long_run_of_nan_torque_refuses_the_test_naming_the_samples(copy):
    csv_path = copy / "force_angle" / "timeseries.csv"
    _set_column(csv_path, "torque_Nm", "nan", range(700, 706))  # 6 samples from t = 7 s
    with pytest.raises(BatteryDataError) as err:
        load_battery(copy)
    msg = str(err.value)
    assert str(csv_path) in msg and "torque_Nm has 6 NaN samples in a row in isometric phase 1" in msg
    assert "(t = 7 to 7.05 s)" in msg and "more than the 5 the fit interpolates" in msg


def test_free_leg_test_needs_no_torque(copy):
    _set_column(copy / "pendulum" / "timeseries.csv", "torque_Nm", "nan")
    b = load_battery(copy)
    assert np.all(np.isnan(b["pendulum"].phases[0].torque))


def test_nan_angle_in_the_pendulum_names_column_and_phase(copy):
    csv_path = copy / "pendulum" / "timeseries.csv"
    _set_column(csv_path, "theta_meas_deg", "nan", [1700])  # phase 2 (16-24 s), t = 17 s
    with pytest.raises(BatteryDataError) as err:
        load_battery(copy)
    msg = str(err.value)
    assert str(csv_path) in msg
    assert "theta_meas_deg has 1 NaN sample(s) in phase 2" in msg and "t = 17 s" in msg


def test_nan_current_names_its_column(copy):
    csv_path = copy / "activation" / "timeseries.csv"
    _set_column(csv_path, "current_mA", "nan", [10, 11])
    with pytest.raises(BatteryDataError, match=r"column current_mA has 2 NaN sample\(s\) in phase 0"):
        load_battery(copy)


@pytest.mark.parametrize("test", ["recruitment", "pendulum"])
def test_truncated_record_is_too_short(copy, test):
    csv_path = copy / test / "timeseries.csv"
    _edit_csv(csv_path, lambda header, data: [header] + data[: len(data) // 2])
    with pytest.raises(BatteryDataError) as err:
        load_battery(copy)
    msg = str(err.value)
    assert str(csv_path) in msg and "too short" in msg
    # recruitment: its only phase (7300 samples) has half; pendulum: phase 2 (16-24 s) has none
    assert (
        ("phase 0 should have 7300 samples" in msg)
        if test == "recruitment"
        else ("phase 2 should have 800 samples" in msg and "the record has 0" in msg)
    )


def test_same_test_twice_is_refused(copy):
    shutil.copytree(copy / "pendulum", copy / "pendulum_again")
    with pytest.raises(BatteryDataError) as err:
        load_battery(copy)
    msg = str(err.value)
    assert "'pendulum' appears twice" in msg
    assert str(copy / "pendulum") in msg and str(copy / "pendulum_again") in msg


def test_folder_that_does_not_exist(tmp_path):
    missing = tmp_path / "no-such-battery"
    with pytest.raises(BatteryDataError, match=r"battery folder .*no-such-battery does not exist"):
        load_battery(missing)


def test_metadata_that_is_not_json_is_named(copy):
    (copy / "activation" / "metadata.json").write_text("{not json")
    with pytest.raises(BatteryDataError, match=r"activation/metadata.json: not valid JSON"):
        load_battery(copy)


def test_trial_without_timeseries_is_named(copy):
    (copy / "dynamic" / "timeseries.csv").unlink()
    with pytest.raises(BatteryDataError, match=r"dynamic: no timeseries.csv"):
        load_battery(copy)


def test_csv_missing_a_column_is_a_battery_error(copy):
    csv_path = copy / "recruitment" / "timeseries.csv"

    def drop(header, data):
        j = header.index("torque_Nm")
        return [r[:j] + r[j + 1 :] for r in [header] + data]

    _edit_csv(csv_path, drop)
    with pytest.raises(BatteryDataError, match="timeseries.csv"):
        load_battery(copy)


# ============================================================================ 4. anthropometry
def test_winter_segment_numbers():
    seg = winter_segment(75.0, 0.42)
    m = 0.061 * 75.0  # Winter (2009) Table 4.1, leg and foot
    l = 0.606 * 0.42
    J = m * (0.735 * 0.42) ** 2  # radius of gyration about the knee (proximal end)
    assert seg.m == pytest.approx(4.575, rel=1e-12) == pytest.approx(m)
    assert seg.l == pytest.approx(0.25452, rel=1e-12) == pytest.approx(l)
    assert seg.J == pytest.approx(J, rel=1e-12)
    assert seg.J == pytest.approx(0.435978, rel=1e-5)
    assert seg.J > seg.m * seg.l**2
    assert "Winter" in seg.source and "75" in seg.source


@pytest.mark.parametrize(
    "args, name, rng",
    [
        ((19.9, 0.42), "body_mass_kg", "[20, 250] kg"),
        ((251.0, 0.42), "body_mass_kg", "[20, 250] kg"),
        ((float("nan"), 0.42), "body_mass_kg", "[20, 250] kg"),
        ((75.0, 0.19), "shank_length_m", "[0.2, 0.7] m"),
        ((75.0, 0.71), "shank_length_m", "[0.2, 0.7] m"),
        ((75.0, float("inf")), "shank_length_m", "[0.2, 0.7] m"),
    ],
)
def test_winter_segment_out_of_range(args, name, rng):
    with pytest.raises(InputError) as err:
        winter_segment(*args)
    msg = str(err.value)
    assert f"`{name}`" in msg and rng in msg


def test_winter_segment_documented_corner_is_accepted_or_names_the_arguments():
    try:
        seg = winter_segment(250.0, 0.7)
    except InputError as err:
        assert "body_mass_kg" in str(err) or "shank_length_m" in str(err)
    else:
        assert seg.J == pytest.approx(0.061 * 250.0 * (0.735 * 0.7) ** 2)


def test_segment_inputs_refuse_inertia_below_m_l_squared():
    with pytest.raises(InputError) as err:
        SegmentInputs(4.0, 0.3, 0.3)
    msg = str(err.value)
    assert "J = 0.3" in msg and "m l^2 = 0.36" in msg
    seg = SegmentInputs(4.0, 0.3, 4.0 * 0.3**2)  # a point mass: the least possible
    assert seg.J == pytest.approx(0.36)


@pytest.mark.parametrize(
    "m, l, J, name, rng",
    [
        (0.4, 0.25, 0.4, "m", "[0.5, 20.0] kg"),
        (21.0, 0.25, 2.0, "m", "[0.5, 20.0] kg"),
        (float("nan"), 0.25, 0.4, "m", "[0.5, 20.0] kg"),
        (4.0, 0.04, 0.4, "l", "[0.05, 0.6] m"),
        (4.0, 0.61, 2.0, "l", "[0.05, 0.6] m"),
        (4.0, 0.25, 0.005, "J", "[0.01, 3.0] kg m^2"),
        (4.0, 0.25, 3.1, "J", "[0.01, 3.0] kg m^2"),
        (4.0, 0.25, "0.4", "J", "[0.01, 3.0] kg m^2"),
    ],
)
def test_segment_inputs_out_of_range_name_the_field(m, l, J, name, rng):
    with pytest.raises(InputError) as err:
        SegmentInputs(m, l, J)
    msg = str(err.value)
    assert f"`{name}`" in msg and rng in msg


# ============================================================================ 5. command line
def _cli(capsys, argv):
    rc = main(argv)
    captured = capsys.readouterr()
    return rc, captured.err


def test_identify_segment_options_go_together(capsys, tmp_path):
    out = tmp_path / "x.toml"
    rc, err = _cli(capsys, ["identify", str(tmp_path), "--out", str(out), "--mass-kg", "4"])
    assert rc == 2
    assert "--mass-kg, --com-m and --inertia-kgm2 go together" in err
    assert "missing" not in err  # refused before the data are read
    assert not out.exists()
    rc, err = _cli(capsys, ["identify", str(tmp_path), "--out", str(out), "--body-mass-kg", "75"])
    assert rc == 2 and "--body-mass-kg and --shank-length-m go together" in err


def test_identify_refuses_segment_given_both_ways(capsys, tmp_path):
    out = tmp_path / "x.toml"
    rc, err = _cli(
        capsys,
        [
            "identify",
            str(tmp_path),
            "--out",
            str(out),
            "--mass-kg",
            "4",
            "--com-m",
            "0.25",
            "--inertia-kgm2",
            "0.4",
            "--body-mass-kg",
            "75",
        ],
    )
    assert rc == 2
    assert "either directly" in err and "--body-mass-kg" in err and "not both" in err
    assert not out.exists()


def test_identify_segment_values_out_of_range(capsys, tmp_path):
    out = tmp_path / "x.toml"
    rc, err = _cli(
        capsys, ["identify", str(tmp_path), "--out", str(out), "--body-mass-kg", "300", "--shank-length-m", "0.4"]
    )
    assert rc == 2 and "`body_mass_kg` must be in [20, 250] kg" in err
    rc, err = _cli(
        capsys,
        ["identify", str(tmp_path), "--out", str(out), "--mass-kg", "4", "--com-m", "0.3", "--inertia-kgm2", "0.3"],
    )
    assert rc == 2 and "below m l^2" in err


def test_identify_on_a_folder_without_a_battery(capsys, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    out = tmp_path / "fit.toml"
    rc, err = _cli(capsys, ["identify", str(empty), "--out", str(out)])
    assert rc == 2
    assert "pendulum, recruitment, force_angle, activation, dynamic missing" in err and "found: none" in err
    assert not out.exists()


def test_identify_out_must_be_toml(capsys, battery, tmp_path):
    out = tmp_path / "fitted.txt"
    rc, err = _cli(capsys, ["identify", str(battery[0]), "--out", str(out)])
    assert rc == 2
    assert "--out must be a .toml participant file" in err and "fitted.txt" in err
    assert not out.exists()


def test_collect_id_unknown_test(capsys, tmp_path):
    out = tmp_path / "b"
    rc, err = _cli(capsys, ["collect-id", "--out", str(out), "--tests", "pendulum,nonsense"])
    assert rc == 2
    assert "unknown identification test(s) nonsense" in err
    assert "allowed: pendulum, recruitment, force_angle, activation, dynamic, fatigue" in err
    assert not out.exists()  # refused before anything is written


def test_collect_id_duplicated_test_is_not_reported_as_stopped(capsys, tmp_path):
    out = tmp_path / "b"
    rc, err = _cli(capsys, ["collect-id", "--out", str(out), "--tests", "pendulum,pendulum"])
    assert rc in (0, 2), err  # run once (0) or refused as a duplicate (2), not "stopped early" (3)
    if rc == 0:
        assert (out / "pendulum" / "timeseries.csv").is_file()


# ============================================================================ 6. metadata and data the fit cannot use
def _edit_meta(path: Path, edit) -> None:
    meta = json.loads(path.read_text())
    edit(meta)
    path.write_text(json.dumps(meta))


@pytest.mark.parametrize(
    "edit, expected",
    [
        (lambda m: m["identification"]["phases"][0].pop("start_s"), "identification.phases[0] needs setup"),
        (lambda m: m["identification"]["phases"][0].update(setup="hanging"), "identification.phases[0] needs setup"),
        (lambda m: m["identification"].update(test="sprint"), "identification.test must be one of"),
        (lambda m: m.update(identification="pendulum"), "identification.test must be one of"),
        (lambda m: m.update(stop_reason="stopped: sensor fault"), "stopped early (stopped: sensor fault)"),
    ],
)
def test_malformed_metadata_is_a_battery_error(copy, edit, expected):
    _edit_meta(copy / "pendulum" / "metadata.json", edit)
    with pytest.raises(BatteryDataError) as err:
        load_battery(copy)
    assert expected in str(err.value) and "pendulum" in str(err.value)


def test_tests_of_different_legs_are_not_one_battery(copy):
    _edit_meta(copy / "dynamic" / "metadata.json", lambda m: m.update(seed=5))
    with pytest.raises(BatteryDataError, match=r"differ in `seed`"):
        load_battery(copy)


def test_a_gap_in_the_sampling_grid_is_named(copy):
    csv_path = copy / "activation" / "timeseries.csv"
    _edit_csv(csv_path, lambda header, data: [header] + data[:300] + data[301:] + [data[-1]])
    with pytest.raises(BatteryDataError, match=r"gaps in column t_s|too short"):
        load_battery(copy)


def test_a_recruitment_test_whose_torque_never_rose_is_refused_by_the_fit(copy):
    from fesmpc.identification import identify

    _set_column(copy / "recruitment" / "timeseries.csv", "torque_Nm", "0.01")
    with pytest.raises(BatteryDataError, match=r"recruitment.*not clearly above the load cell's noise"):
        identify(load_battery(copy))


def test_the_fit_report_says_which_torque_samples_were_interpolated(copy, tmp_path):
    from fesmpc.workflows.identify import IdentifyConfig, run_identify

    _set_column(copy / "recruitment" / "timeseries.csv", "torque_Nm", "nan", [150, 151])
    out = run_identify(IdentifyConfig(str(copy), str(tmp_path / "fitted.toml"), closed_loop=False))
    report = out.report[0].read_text()
    assert "data repaired: recruitment, phase" in report and "2 NaN torque sample(s) interpolated" in report
