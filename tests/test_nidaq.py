"""NI-DAQmx sensors without NI hardware or driver: the errors that say what to install, the conversions, and the
task configuration and reader thread against a stand-in task whose calls are checked against the real nidaqmx
signatures. Nothing here has run on a real or NI-simulated device."""

import inspect
import math
import subprocess
import sys
import threading
import time

import nidaqmx  # a test dependency (the package installs without NI's driver): missing, it is a failure
import pytest
from nidaqmx.constants import AcquisitionType, AngleUnits, EncoderType, TerminalConfiguration, VoltageUnits
from nidaqmx.task import Timing
from nidaqmx.task.collections import AIChannelCollection, CIChannelCollection

from fesmpc.devices import nidaq
from fesmpc.devices.base import DeviceError, Sensor
from fesmpc.devices.nidaq import (
    NidaqAnalog,
    NidaqEncoder,
    encoder_deg_to_angle_rad,
    volts_to_angle_rad,
    volts_to_torque_Nm,
)
from fesmpc.errors import InputError


def test_fesmpc_imports_without_nidaqmx():
    code = (
        "import sys; sys.modules['nidaqmx'] = None\n"
        "import fesmpc.devices.nidaq as n\n"
        "try:\n    n.NidaqEncoder('Dev1/ctr0', pulses_per_rev=1000).start()\n"
        "except n.DeviceError as e:\n    print(e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert "pip install" in out.stdout and "nidaqmx" in out.stdout and "installdriver" in out.stdout
    lazy = subprocess.run(
        [sys.executable, "-c", "import sys, fesmpc.devices.nidaq; print('nidaqmx' in sys.modules)"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    assert lazy.stdout.strip() == "False"  # imported only when a sensor starts


def _driver_installed() -> bool:
    try:
        _ = nidaqmx.system.System.local().driver_version
    except Exception:  # noqa: BLE001 - DaqNotFoundError without the driver
        return False
    return True


@pytest.mark.skipif(_driver_installed(), reason="NI-DAQmx driver is installed here")
@pytest.mark.parametrize(
    "sensor", [NidaqEncoder("Dev1/ctr0", pulses_per_rev=1000), NidaqAnalog("Dev1/ai0", volts_per_deg=0.05)]
)
def test_without_the_driver_start_says_what_to_install(sensor):
    threads = set(threading.enumerate())
    with pytest.raises(DeviceError, match="driver is not installed") as err:
        sensor.start()
    assert "python -m nidaqmx installdriver" in str(err.value)
    assert set(threading.enumerate()) == threads
    sensor.close()


def test_conversions():
    assert encoder_deg_to_angle_rad(90.0) == pytest.approx(math.pi / 2)
    assert encoder_deg_to_angle_rad(10.0, offset_deg=100.0, invert=True) == pytest.approx(math.radians(90.0))
    assert volts_to_angle_rad(2.5, volts_per_deg=0.025, offset_v=0.5) == pytest.approx(math.radians(80.0))
    assert volts_to_angle_rad(-1.0, volts_per_deg=-0.01) == pytest.approx(math.radians(100.0))
    assert volts_to_torque_Nm(1.2, Nm_per_volt=50.0, offset_v=0.2) == pytest.approx(50.0)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: NidaqEncoder("Dev1/ctr0", pulses_per_rev=0), "pulses_per_rev"),
        (lambda: NidaqEncoder("Dev1/ctr0", pulses_per_rev=1000, sample_rate_hz=0), "sample_rate_hz"),
        (lambda: NidaqAnalog("Dev1/ai0"), "exactly one"),
        (lambda: NidaqAnalog("Dev1/ai0", volts_per_deg=0.01, Nm_per_volt=1.0), "exactly one"),
        (lambda: NidaqAnalog("Dev1/ai0", Nm_per_volt=0.0), "non-zero"),
        (lambda: NidaqAnalog("Dev1/ai0", Nm_per_volt=1.0, min_v=5, max_v=1), "min_v"),
        (lambda: NidaqAnalog("Dev1/ai0", Nm_per_volt=1.0, terminal="single"), "terminal"),
    ],
)
def test_bad_settings(make, match):
    with pytest.raises(InputError, match=match):
        make()


# ------------------------------------------------------------------------------------------ stand-in task
class _Recorder:
    def __init__(self, calls, real_class):
        self._calls, self._real = calls, real_class

    def __getattr__(self, name):
        real = getattr(self._real, name)

        def call(*args, **kwargs):
            inspect.signature(real).bind(self, *args, **kwargs)  # the real method takes these arguments
            self._calls.append((name, args, kwargs))

        return call


class FakeTask:
    """Records the configuration calls; ``read`` hands out queued data (a list per call) or raises."""

    def __init__(self):
        self.calls = []
        self.ci_channels = _Recorder(self.calls, CIChannelCollection)
        self.ai_channels = _Recorder(self.calls, AIChannelCollection)
        self.timing = _Recorder(self.calls, Timing)
        self.queue = []
        self.lock = threading.Lock()
        self.in_stream = type("InStream", (), {"avail_samp_per_chan": 0})()
        self.stopped = self.closed = False

    def start(self):
        self.calls.append(("start", (), {}))

    def read(self, number_of_samples_per_channel, timeout):
        inspect.signature(nidaqmx.Task.read).bind(
            self, number_of_samples_per_channel=number_of_samples_per_channel, timeout=timeout
        )
        with self.lock:
            item = self.queue.pop(0) if self.queue else None
        if item is None:
            time.sleep(min(timeout, 0.005))
            raise nidaqmx.errors.DaqReadError("timed out", -200284, 0)
        if isinstance(item, Exception):
            raise item
        return item

    def stop(self):
        self.stopped = True

    def close(self):
        self.closed = True


@pytest.fixture
def fake(monkeypatch):
    task = FakeTask()
    monkeypatch.setattr(nidaq, "_new_task", lambda module, name: task)
    return task


def wait_for(predicate, timeout_s=1.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.002)
    return False


def test_encoder_configuration_and_reading(fake):
    enc = NidaqEncoder(
        "Dev1/ctr0",
        pulses_per_rev=1000,
        offset_deg=5.0,
        sample_rate_hz=1000.0,
        sample_clock_source="/Dev1/ai/SampleClock",
    )
    assert isinstance(enc, Sensor) and enc.quantity == "angle" and enc.samples_per_read == 2
    with enc:
        name, args, kwargs = fake.calls[0]
        assert name == "add_ci_ang_encoder_chan" and args == ("Dev1/ctr0",)
        assert kwargs["decoding_type"] == EncoderType.X_4 and kwargs["units"] == AngleUnits.DEGREES
        assert kwargs["pulses_per_rev"] == 1000 and kwargs["zidx_enable"] is False
        name, args, kwargs = fake.calls[1]
        assert name == "cfg_samp_clk_timing" and args == (1000.0,)
        assert kwargs["sample_mode"] == AcquisitionType.CONTINUOUS and kwargs["source"] == "/Dev1/ai/SampleClock"
        assert fake.calls[2][0] == "start"
        first = enc.read()
        assert not first.fresh and math.isnan(first.value)
        with fake.lock:
            fake.queue.append([10.0, 20.0])
        assert wait_for(lambda: enc.read().seq == 1)
        s = enc.read()
        assert not s.fresh  # consumed by the read in wait_for
        with fake.lock:
            fake.queue.append([30.0, 40.0])
        assert wait_for(lambda: enc._n == 4)
        s = enc.read()
        assert s.fresh and s.seq == 3 and s.t_device_s == pytest.approx(0.003)
        assert s.value == pytest.approx(math.radians(45.0))
        time.sleep(enc.stale_after_s + 0.01)
        assert not enc.read().fresh
    assert fake.stopped and fake.closed


def test_analog_torque_configuration_and_a_read_error(fake):
    cell = NidaqAnalog(
        "Dev1/ai1", Nm_per_volt=20.0, offset_v=0.1, min_v=-5.0, max_v=5.0, terminal="diff", sample_rate_hz=500.0
    )
    assert cell.quantity == "torque"
    with cell:
        name, args, kwargs = fake.calls[0]
        assert name == "add_ai_voltage_chan" and args == ("Dev1/ai1",)
        assert kwargs["terminal_config"] == TerminalConfiguration.DIFF and kwargs["units"] == VoltageUnits.VOLTS
        assert (kwargs["min_val"], kwargs["max_val"]) == (-5.0, 5.0)
        with fake.lock:
            fake.queue += [[0.6], nidaqmx.errors.DaqReadError("buffer overwritten", -200279, 0)]
        assert wait_for(lambda: any(e["kind"] == "sensor_port" for e in cell.drain_events()))
        s = cell.read()
        assert s.fresh and s.value == pytest.approx(10.0)
        time.sleep(cell.stale_after_s + 0.01)
        assert not cell.read().fresh  # the stream stopped: stale from now on


def test_a_refused_configuration_closes_the_task(fake, monkeypatch):
    def refuse(*args, **kwargs):
        raise nidaqmx.errors.DaqError("Device identifier is invalid", -200220)

    monkeypatch.setattr(fake, "timing", type("T", (), {"cfg_samp_clk_timing": staticmethod(refuse)})())
    with pytest.raises(DeviceError, match="Dev1/ai0"):
        NidaqAnalog("Dev1/ai0", volts_per_deg=0.05).start()
    assert fake.closed
