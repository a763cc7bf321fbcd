"""Rig files: valid ones load; bad ones are errors that name the field and the allowed range."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from fesmpc.devices.rigfile import DEVICE_LIMITS, RigFileError, load_rig_file, rig_file_from_dict
from fesmpc.model import load_participant

STIM = {"device": "rehastim2", "port": "/dev/ttyUSB0", "channel": 1, "pulse_width_us": 300, "frequency_hz": 33}
ANGLE = {"device": "serial-encoder", "port": "/dev/ttyACM0", "counts_per_rev": 4000}


def _err(data: dict) -> str:
    with pytest.raises(RigFileError) as err:
        rig_file_from_dict(data, "rig.toml")
    return str(err.value)


def test_the_issues_example_loads(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_text(
        '[stimulator]\ndevice = "rehastim2"\nport = "/dev/ttyUSB0"\nchannel = 1\npulse_width_us = 300\n'
        'frequency_hz = 33\n[angle]\ndevice = "serial-encoder"\nport = "/dev/ttyACM0"\n'
        "counts_per_rev = 4000\n"
    )
    rig = load_rig_file(p)
    assert rig.stimulator.channel_list == (1,) and rig.angle.counts_per_rev == 4000
    assert rig.current_limit_mA(load_participant("P1").stimulation.I_max_mA) == 70.0  # the participant's
    two = rig_file_from_dict({"stimulator": {**STIM, "channel": None, "channels": [1, 2], "current_limit_mA": 40}})
    assert two.stimulator.channel_list == (1, 2) and two.current_limit_mA(70.0) == 40.0  # the rig's, stricter


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("device", "rehastim3", r"field `stimulator.device`: Input should be 'rehastim2' or 'p24'"),
        (
            "pulse_width_us",
            600,
            r"field `stimulator.pulse_width_us`: must be in \[20, 500\] us for the RehaStim 2, got 600",
        ),
        ("pulse_width_us", 10, r"must be in \[20, 500\] us for the RehaStim 2, got 10"),
        ("frequency_hz", 200, r"field `stimulator.frequency_hz`: must be in \[0.9756, 125\] Hz for the RehaStim 2"),
        ("current_limit_mA", 140, r"field `stimulator.current_limit_mA`: must be at most the RehaStim 2's 126 mA"),
        ("channel", 9, r"field `stimulator.channel`: Input should be less than or equal to 8"),
    ],
)
def test_bad_stimulator_fields_name_the_field_and_the_range(field, value, message):
    import re

    assert re.search(message, _err({"stimulator": {**STIM, field: value}, "angle": ANGLE}))


def test_device_ranges_differ():
    p24 = {**STIM, "device": "p24", "frequency_hz": 200, "pulse_width_us": 1000}
    assert rig_file_from_dict({"stimulator": p24}).stimulator.frequency_hz == 200  # fine for the P24
    assert "for the P24, got 3000" in _err({"stimulator": {**p24, "frequency_hz": 3000}})
    assert "must be at most the P24's 130 mA" in _err({"stimulator": {**p24, "current_limit_mA": 131}})
    assert DEVICE_LIMITS["p24"].current_max_mA > DEVICE_LIMITS["rehastim2"].current_max_mA


def test_missing_port_unknown_keys_and_missing_tables():
    assert "field `stimulator.port`: missing required field" in _err(
        {"stimulator": {k: v for k, v in STIM.items() if k != "port"}}
    )
    assert "field `stimulator.colour`: unknown key (not part of the rig format)" in _err(
        {"stimulator": {**STIM, "colour": "red"}}
    )
    assert "field `angle.port`: is required for a serial encoder" in _err(
        {"stimulator": STIM, "angle": {k: v for k, v in ANGLE.items() if k != "port"}}
    )
    assert "field `angle.stream`: is required for device 'lsl'" in _err(
        {"stimulator": STIM, "angle": {"device": "lsl"}}
    )
    assert "exactly one of `channel`" in _err({"stimulator": {**STIM, "channels": [1, 2]}})
    only_stim = rig_file_from_dict({"stimulator": STIM}, "stim-only.toml")
    with pytest.raises(RigFileError, match="field `angle`: missing required table"):
        only_stim.require_angle()


def test_unreadable_files(tmp_path):
    with pytest.raises(RigFileError, match="does not exist"):
        load_rig_file(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[stimulator\n")
    with pytest.raises(RigFileError, match="is not valid TOML"):
        load_rig_file(bad)


def test_cli_reports_a_bad_rig_file_before_opening_anything(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_text(
        '[stimulator]\ndevice = "rehastim2"\nport = "/dev/ttyUSB0"\nchannel = 1\npulse_width_us = 900\n'
        'frequency_hz = 33\n[angle]\ndevice = "serial-encoder"\nport = "/dev/ttyACM0"\ncounts_per_rev = 4000\n'
    )
    for args in (["run", "regulation", "--rig", str(p)], ["stim-check", "--rig", str(p), "--current-mA", "20"]):
        r = subprocess.run([sys.executable, "-m", "fesmpc.cli", *args], capture_output=True, text=True)
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert "field `stimulator.pulse_width_us`: must be in [20, 500] us for the RehaStim 2, got 900" in r.stderr


@pytest.mark.parametrize(
    "device, stimulator, message",
    [
        (
            "rehastim2",
            "pulse_width_us = 300.5\nfrequency_hz = 33",
            "field `stimulator.pulse_width_us`: must be a whole number of microseconds in [20, 500] us for the "
            "RehaStim 2",
        ),
        ("rehastim2", "channels = [2, 1]\npulse_width_us = 300\nfrequency_hz = 33", "increasing order"),
        (
            "p24",
            "pulse_width_us = 600\nfrequency_hz = 1000",
            "field `stimulator.pulse_width_us`: must be in [1, 500] us at `frequency_hz` 1000 Hz",
        ),
    ],
)
def test_what_the_driver_refuses_the_rig_file_refuses_before_any_port_is_opened(tmp_path, device, stimulator, message):
    """The rig file checks each stimulator with the limits its driver declares: a setting the driver would
    refuse in its I/O thread (exit 3, "device error", after the port was opened) is a field error of the file
    (exit 2), and the stimulator's port (a pseudo-terminal here) never sees a byte."""
    master, slave = os.openpty()
    try:
        channel = "" if "channels" in stimulator else "channel = 1\n"
        p = tmp_path / "rig.toml"
        p.write_text(
            f'[stimulator]\ndevice = "{device}"\nport = "{os.ttyname(slave)}"\n{channel}{stimulator}\n'
            '[angle]\ndevice = "serial-encoder"\nport = "/dev/null"\ncounts_per_rev = 4000\n'
        )
        for args in (["run", "regulation", "--rig", str(p)], ["stim-check", "--rig", str(p), "--current-mA", "20"]):
            r = subprocess.run([sys.executable, "-m", "fesmpc.cli", *args], capture_output=True, text=True)
            assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
            assert message in r.stderr, r.stderr
        os.set_blocking(master, False)
        with pytest.raises(BlockingIOError):
            os.read(master, 1024)  # nothing was written to the port
    finally:
        os.close(master)
        os.close(slave)


def test_a_trial_parses_its_rig_once_into_a_typed_choice(tmp_path, monkeypatch):
    """The rig option is parsed once when the configuration is built (a rig file read and validated then),
    into the typed choice every layer uses; a copy of the configuration keeps it unless the rig changes."""
    import fesmpc.runtime.rig_choice as rig_choice
    from fesmpc.experiments.config import RunConfig

    path = tmp_path / "rig.toml"
    path.write_text(
        '[stimulator]\ndevice = "rehastim2"\nport = "/dev/fesmpc-never-opened"\nchannel = 1\npulse_width_us = 300\n'
        'frequency_hz = 33\n[angle]\ndevice = "serial-encoder"\nport = "/dev/x"\ncounts_per_rev = 4000\n'
    )
    reads = []
    real = rig_choice.load_rig_file
    monkeypatch.setattr(rig_choice, "load_rig_file", lambda p: (reads.append(p), real(p))[1])
    cfg = RunConfig(rig=str(path))
    assert isinstance(cfg.rig_choice, rig_choice.RigFileChoice) and cfg.rig_choice.file.stimulator.channel == 1
    copy = cfg.replace(log=str(tmp_path / "s.jsonl"), stop_file=str(tmp_path / "stop"))
    assert copy.rig_choice is cfg.rig_choice and len(reads) == 1
    assert isinstance(RunConfig(rig="udp://127.0.0.1:5005").rig_choice, rig_choice.UdpRigChoice)
    assert isinstance(cfg.replace(rig=None).rig_choice, rig_choice.SimulatedLegChoice)
    assert cfg.on_rig and not cfg.replace(rig=None).on_rig
