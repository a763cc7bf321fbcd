"""Protocol files: the built-ins and the errors for bad ones."""

from importlib import resources

import pytest

from fesmpc.experiments.protocols import ProtocolFileError, builtin_protocols, load_protocol
from fesmpc.model import load_participant

STEPS = (resources.files("fesmpc.experiments") / "data" / "steps.toml").read_text()


def test_builtins():
    assert builtin_protocols() == [
        "disturbance",
        "fatigue",
        "hybrid",
        "id-activation",
        "id-dynamic",
        "id-fatigue",
        "id-force-angle",
        "id-pendulum",
        "id-recruitment",
        "regulation",
        "steps",
    ]
    steps = load_protocol("steps")
    assert steps.steady_windows == ((10.0, 15.0), (20.0, 25.0), (30.0, 35.0))
    assert steps.start_s == 5.0 and steps.duration_s == 35.0
    fat = load_protocol("fatigue")
    assert fat.load_kg == pytest.approx(6.804, abs=1e-3) and fat.fatigue and fat.isometric.post_s == 30.0
    dist = load_protocol("disturbance")
    assert [d.t_s for d in dist.disturbances] == [15.0, 25.0]


@pytest.mark.parametrize(
    "edit, fragment",
    [
        (
            lambda t: t.replace("[25.0, 60.0]]", "[25.0, 60.0], [24.0, 30.0]]"),
            "field `reference`: entry 3: start times must increase",
        ),
        (lambda t: t.replace("[[5.0, 40.0],", "[[-1.0, 40.0],"), "entry 0: start time must be >= 0 s"),
        (
            lambda t: t.replace("[30.0, 35.0]]", "[30.0, 40.0]]"),
            "windows.steady[2] = [30.0, 40.0] ends after duration_s = 35.0 s",
        ),
        (
            lambda t: t.replace("[[10.0, 15.0],", "[[10.0, 21.0],"),
            "field `windows.steady`: windows [10.0, 21.0] and [20.0, 25.0] overlap",
        ),
        (lambda t: t.replace("[[5.0, 10.0],", "[[10.0, 5.0],"), "window 0 must satisfy 0 <= start < end"),
        (lambda t: "colour = 'red'\n" + t, "field `colour`: unknown key"),
        (lambda t: t + "\ncolour = 'red'\n", "field `windows.colour`: unknown key"),
        (lambda t: t.replace("duration_s = 35.0", "duration_s = 35.0\nload_lb = -3.0"), "field `load_lb`"),
        (lambda t: t.replace('name = "steps"\n', ""), "field `name`: missing required field"),
    ],
)
def test_bad_protocol_files(tmp_path, edit, fragment):
    path = tmp_path / "p.toml"
    path.write_text(edit(STEPS))
    with pytest.raises(ProtocolFileError) as info:
        load_protocol(str(path))
    assert fragment in str(info.value), str(info.value)
    assert str(path) in str(info.value)


def test_reference_the_participant_cannot_hold(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text(STEPS.replace("[[5.0, 40.0], [15.0, 20.0]", "[[5.0, 40.0], [15.0, 95.0]"))
    proto = load_protocol(str(path))
    with pytest.raises(
        ProtocolFileError, match=r"field `reference\[1\]` \(95 deg at 15 s\): participant P1: .*cannot hold"
    ):
        proto.check_for(load_participant("P1"))


def test_unknown_protocol():
    with pytest.raises(ProtocolFileError, match="unknown protocol 'walking'"):
        load_protocol("walking")
