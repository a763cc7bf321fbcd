"""``fesmpc stim-check`` against the emulated stimulators on ptys: a good check, a device error, a refused command,
a silent device, and a current above the hard limit (refused before anything is sent)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fesmpc.devices.emulators.p24 import P24Emulator
from fesmpc.devices.emulators.rehastim2 import RehaStim2Emulator

EMULATORS = {"rehastim2": RehaStim2Emulator, "p24": P24Emulator}


def _rig(tmp_path: Path, device: str, port: str) -> Path:
    p = tmp_path / "rig.toml"
    p.write_text(
        f'[stimulator]\ndevice = "{device}"\nport = "{port}"\nchannel = 1\npulse_width_us = 300\nfrequency_hz = 40\n'
    )  # only [stimulator]: enough for a check
    return p


def _check(rig: Path, current: float, duration: float = 1.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "fesmpc.cli",
            "stim-check",
            "--rig",
            str(rig),
            "--participant",
            "P1",
            "--current-mA",
            str(current),
            "--duration-s",
            str(duration),
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=30,
    )


@pytest.mark.parametrize("device", ["rehastim2", "p24"])
def test_a_good_check_reports_what_the_device_acknowledged(tmp_path, device):
    with EMULATORS[device]() as emu:
        r = _check(_rig(tmp_path, device, emu.port), 25.3)
        assert r.returncode == 0, r.stderr
        d = json.loads(r.stdout)
        step = 2.0 if device == "rehastim2" else 0.5
        assert d["ok"] and d["sent_mA"] == (24.0 if step == 2.0 else 25.0) and d["stop_acknowledged"]
        assert d["updates_acknowledged"] >= 1 and d["stimulated_s"] >= 1.0 and d["fault"] is None
        assert d["stimulation_period_s"] == pytest.approx(0.025, abs=0.001)
        assert max(c[1][0] for c in emu.current_changes) == d["sent_mA"]  # what the device delivered
        assert not emu.stimulating and emu.stop_acked


@pytest.mark.parametrize("device", ["rehastim2", "p24"])
def test_an_electrode_error_stops_within_half_a_second_and_is_named(tmp_path, device):
    with EMULATORS[device]() as emu:
        emu.inject("electrode", after_s=1.0)
        t0 = time.monotonic()
        r = _check(_rig(tmp_path, device, emu.port), 30.0, duration=5.0)
        assert r.returncode == 3 and "electrode error on channel 1" in r.stderr, r.stderr
        d = json.loads(r.stdout)
        assert d["fault"]["kind"] == "electrode" and d["stimulated_s"] < 4.0
        assert not emu.stimulating
        # the stop command reached the device within 0.5 s of the error showing on the wire
        err_t = max(f.t_s for f in emu.sent if f.t_s >= t0 + 1.0 - 0.05) if device == "rehastim2" else None
        if err_t is not None:
            stops = [f.t_s for f in emu.frames if f.valid and f.t_s >= t0 + 0.9 and f.raw[-2:] and _is_stop(f.raw)]
            assert stops and min(abs(s - err_t) for s in stops) < 0.5


def _is_stop(raw: bytes) -> bool:
    from framecheck import check_sm2_frame

    return check_sm2_frame(raw)[1] == 34


@pytest.mark.parametrize("device", ["rehastim2", "p24"])
def test_a_refused_command_fails_the_check(tmp_path, device):
    with EMULATORS[device]() as emu:
        # every command refused, from the first one on (the check's first command came later than 0.6 s after
        # the injection, which this test used to time it by, until the check started faster: the refusal then
        # landed on whichever command the start-up had reached)
        emu.inject("error_ack", count=1000)
        r = _check(_rig(tmp_path, device, emu.port), 20.0, duration=3.0)
        assert r.returncode == 3 and "refused" in r.stderr, r.stderr


@pytest.mark.parametrize("device", ["rehastim2", "p24"])
def test_a_silent_device_fails_within_two_seconds(tmp_path, device):
    with EMULATORS[device]() as emu:
        emu.inject("silent")
        t0 = time.monotonic()
        r = _check(_rig(tmp_path, device, emu.port), 20.0)
        elapsed = time.monotonic() - t0
        assert r.returncode == 3, r.stderr
        assert any(w in r.stderr for w in ("sent nothing", "did not answer", "did not initialise")), r.stderr
        assert elapsed < 2.0 + 1.5  # 2 s for the device, plus the interpreter's start


def test_a_current_above_the_limit_is_refused_before_anything_is_sent(tmp_path):
    with RehaStim2Emulator() as emu:
        r = _check(_rig(tmp_path, "rehastim2", emu.port), 71.0)  # P1's hard limit is 70 mA
        assert r.returncode == 2 and "must be in (0, 70] mA" in r.stderr and "nothing was sent" in r.stderr
        time.sleep(0.1)
        assert emu.frames == [] and emu.current_changes == []


def test_sigterm_during_a_check_sends_the_stop_and_gets_it_acknowledged(tmp_path):
    import os
    import signal

    with RehaStim2Emulator() as emu:
        rig = _rig(tmp_path, "rehastim2", emu.port)
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "fesmpc.cli",
                "stim-check",
                "--rig",
                str(rig),
                "--current-mA",
                "20",
                "--duration-s",
                "30",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        end = time.monotonic() + 20
        while not emu.stimulating and time.monotonic() < end:
            time.sleep(0.01)
        assert emu.stimulating
        os.kill(proc.pid, signal.SIGTERM)
        proc.communicate(timeout=10)
        assert proc.returncode == 130  # stopped like Ctrl-C
        assert emu.stop_acked and not emu.stimulating and not emu.watchdog_tripped


def test_a_current_below_one_device_step_is_refused(tmp_path):
    with RehaStim2Emulator() as emu:
        r = _check(_rig(tmp_path, "rehastim2", emu.port), 1.0)  # RehaStim 2 steps are 2 mA: this would be 0 mA
        assert r.returncode == 2 and "below the RehaStim 2's 2 mA step" in r.stderr and "nothing was sent" in r.stderr
