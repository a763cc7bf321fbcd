"""A simulation needs none of the lab's extras; a command that needs a missing one says which to install."""

from __future__ import annotations

import subprocess
import sys

import pytest

RIG = (
    '[stimulator]\ndevice = "{device}"\nport = "/dev/fesmpc-never-opened"\nchannel = 1\npulse_width_us = 300\n'
    "frequency_hz = 33\n"
)


def _without(blocked: list[str], args: list[str]) -> subprocess.CompletedProcess[str]:
    """``fesmpc ARGS`` in a fresh interpreter in which the ``blocked`` packages cannot be imported (as on a
    machine where the extra is not installed)."""
    code = (
        "import sys\n"
        f"for name in {blocked!r}:\n"
        "    sys.modules[name] = None  # import raises ImportError, as for a package that is not installed\n"
        "from fesmpc.cli import main\n"
        f"sys.exit(main({args!r}))\n"
    )
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)


@pytest.mark.parametrize(
    "device, blocked",
    [("rehastim2", ["serial"]), ("p24", ["science_mode_4"])],
)
def test_a_stimulator_without_the_hardware_extra_names_it(tmp_path, device, blocked):
    (tmp_path / "rig.toml").write_text(RIG.format(device=device))
    r = _without(blocked, ["stim-check", "--rig", str(tmp_path / "rig.toml"), "--current-mA", "10"])
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert 'pip install "fesmpc[hardware]"' in r.stderr


def test_the_device_list_and_a_study_name_their_extras(tmp_path):
    r = _without(["serial"], ["devices", "--lsl-timeout-s", "0.1"])
    assert r.returncode == 2 and 'pip install "fesmpc[hardware]"' in r.stderr, r.stderr
    study = tmp_path / "s.toml"
    r = _without(["pyarrow"], ["study", "--example"])
    study.write_text(
        subprocess.run(
            [sys.executable, "-m", "fesmpc.cli", "study", "--example"], capture_output=True, text=True, check=True
        ).stdout
    )
    r = _without(["pyarrow"], ["study", str(study), "--out", str(tmp_path / "out"), "--workers", "1", "--no-progress"])
    assert r.returncode == 2 and 'pip install "fesmpc[study]"' in r.stderr, r.stderr


def test_a_simulation_needs_no_extra(tmp_path):
    """The chapter's protocols run with every extra's package missing."""
    blocked = ["serial", "science_mode_4", "pylsl", "nidaqmx", "websockets", "pyarrow", "distributed", "dask"]
    r = _without(blocked, ["run", "regulation", "--controller", "pid", "--json"])
    assert r.returncode == 0, r.stderr
    assert '"ssrms_deg"' in r.stdout


def test_the_live_monitor_without_its_extra_names_it():
    r = _without(["websockets"], ["run", "regulation", "--controller", "pid", "--monitor", "0"])
    assert r.returncode == 2 and 'pip install "fesmpc[monitor]"' in r.stderr, r.stderr
