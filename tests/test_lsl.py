"""LslSensor against a real pylsl outlet on this machine (few tests: resolving a stream takes a while)."""

import math
import os
import threading
import time
import uuid

import pylsl
import pytest

from fesmpc.devices.base import DeviceError, Sensor
from fesmpc.devices.lsl import LslSensor, list_lsl_streams
from fesmpc.errors import InputError

NAME = f"fesmpcTestKnee-{os.getpid()}-{uuid.uuid4().hex[:6]}"  # unique: other test runs may publish too


@pytest.fixture(scope="module")
def outlet():
    info = pylsl.StreamInfo(NAME, "Angle", 2, 200.0, "float32", NAME)
    out = pylsl.StreamOutlet(info)
    yield out
    del out


def push_for(out, sample, duration_s, period_s=0.005):
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        out.push_sample(sample)
        time.sleep(period_s)


def wait_for(predicate, timeout_s=1.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.002)
    return False


def test_reads_angle_and_torque_in_si(outlet):
    threads = set(threading.enumerate())
    angle = LslSensor(NAME, channel=0, unit="deg", timeout_s=3.0)
    torque = LslSensor(NAME, channel=1, unit="Nm", timeout_s=3.0, stream_type="Angle")
    assert isinstance(angle, Sensor) and angle.quantity == "angle" and torque.quantity == "torque"
    with angle, torque:
        assert angle.info["name"] == NAME and angle.info["channel_count"] == 2
        push_for(outlet, [30.0, 12.5], 0.1)
        assert wait_for(lambda: angle.samples > 0 and torque.samples > 0)
        a, t = angle.read(), torque.read()
        assert a.fresh and a.value == pytest.approx(math.radians(30.0), abs=1e-6) and a.seq == -1
        assert t.fresh and t.value == pytest.approx(12.5)
        assert abs(a.t_device_s - pylsl.local_clock()) < 0.5  # an LSL time stamp on this computer's clock
        assert not angle.read().fresh  # nothing new since the last read
        outlet.push_sample([45.0, 0.0])
        assert wait_for(lambda: angle.read().value == pytest.approx(math.radians(45.0), abs=1e-6))
        time.sleep(angle.stale_after_s + 0.03)  # the outlet stops pushing
        assert not angle.read().fresh
        outlet.push_sample([46.0, 0.0])  # a new sample, but the gap is an event
        assert wait_for(lambda: any(e["kind"] == "sensor_gap" for e in angle.drain_events()))
    assert not any(t.name.startswith("LslSensor") for t in set(threading.enumerate()) - threads)


def test_missing_stream_is_a_clear_error_within_its_timeout(outlet):
    t0 = time.monotonic()
    with pytest.raises(DeviceError) as err:
        LslSensor("NoSuchKneeStream", timeout_s=0.5).start()
    assert time.monotonic() - t0 < 1.5
    message = str(err.value)
    assert "NoSuchKneeStream" in message and NAME in message  # what was asked for, and what was visible


def test_list_streams_and_bad_settings(outlet):
    found = [s for s in list_lsl_streams(timeout_s=0.5) if s["name"] == NAME]
    assert found and found[0]["type"] == "Angle" and found[0]["nominal_srate_hz"] == 200.0
    assert found[0]["channel_format"] == "float32"
    with pytest.raises(DeviceError, match="channel 5"):
        LslSensor(NAME, channel=5, timeout_s=2.0).start()
    with pytest.raises(InputError, match="unit"):
        LslSensor(NAME, unit="mm")
