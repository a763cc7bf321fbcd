"""The stimulator's I/O thread against the emulated RehaStim 2 on a pty: latest wins, changes only, at most one
update per stimulation period, keep-alives well inside the watchdog, limits never exceeded, the stop on close."""

from __future__ import annotations

import math
import time

import pytest
from hypothesis import given, settings, strategies as st

from fesmpc.devices.base import StimulationSettings, quantise_current
from fesmpc.devices.emulators.faults import FaultSpec
from fesmpc.devices.emulators.rehastim2 import RehaStim2Emulator
from fesmpc.devices.sciencemode2 import RehaStim2
from fesmpc.devices.stimulator_io import StimulatorIO
from fesmpc.errors import InputError
from framecheck import check_sm2_frame

SETTINGS = StimulationSettings((1,), 300.0, 40.0, 50.0)  # 25 ms period, 50 mA hard limit


@settings(max_examples=2000, deadline=None, database=None)
@given(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.5, 1.0, 2.0]),
    st.floats(0.0, 200.0, allow_nan=False),
)
def test_quantised_current_is_rounded_down_and_never_above_the_limit(current, step, limit):
    q = quantise_current(current, step, limit)
    assert q >= 0.0 and q <= limit + 1e-9
    assert abs(q / step - round(q / step)) < 1e-9  # a whole number of device steps
    if math.isfinite(current) and current > 0:  # finite positive: never rounded up
        assert q <= current + 1e-9 and (q == min(current, limit) or min(current, limit) - q < step + 1e-9)
    else:
        assert q == 0.0


@pytest.fixture
def io():
    with RehaStim2Emulator() as emu:
        stim = StimulatorIO(RehaStim2(emu.port), SETTINGS)
        period = stim.start()
        yield stim, emu, period
        stim.close()


def _updates(emu, after=0.0):
    return [f.t_s for f in emu.frames if f.valid and f.t_s >= after and check_sm2_frame(f.raw)[1] == 32]


@pytest.fixture
def slow_io():
    """The I/O thread on a device that takes 20 ms to answer every command (a fifth of a slow USB adapter's
    worst latency, still inside one stimulation period)."""
    with RehaStim2Emulator(ack_delay_s=0.02) as emu:
        stim = StimulatorIO(RehaStim2(emu.port), SETTINGS)
        period = stim.start()
        yield stim, emu, period
        stim.close()


def test_latest_wins_changes_only_and_one_update_per_period(slow_io):
    stim, emu, period = slow_io
    assert period == pytest.approx(0.025)
    t0 = time.monotonic()
    calls = []
    for k in range(100):  # the control loop at 100 Hz, four times the pulse rate, a new command every sample
        t_call = time.monotonic()
        stim.set_currents(20.0 + (k % 5) * 2.0)
        calls.append(time.monotonic() - t_call)
        time.sleep(0.01)
    # never waits for the device: a call that waited for an answer would take its 20 ms; a hand-over takes
    # microseconds (bounds far from both, so that a loaded machine's scheduling delays do not decide it)
    assert sorted(calls)[50] < 0.001 and sorted(calls)[90] < 0.01, sorted(calls)[::10]
    stim.set_currents(30.0)
    time.sleep(0.1)
    ups = _updates(emu, t0)
    gaps = [b - a for a, b in zip(ups, ups[1:])]
    assert min(gaps) >= period - 0.002  # at most one update per stimulation period
    assert len(ups) <= 1.0 / period * 1.1 + 2  # far fewer than the 100 commands
    assert stim.stats.superseded > 40  # latest wins
    assert emu.current_mA[0] == 30.0  # the last command arrived
    n = len(_updates(emu))
    stim.set_currents(30.4)  # rounds down to the same 30 mA: nothing to send
    time.sleep(0.1)
    assert len(_updates(emu)) == n


def test_keep_alives_and_the_limit(io):
    stim, emu, period = io
    assert stim.set_currents(90.0) == (50.0,)  # never above the hard limit
    assert stim.set_currents(33.0) == (32.0,)  # rounded down to the device's 2 mA, never up
    time.sleep(1.3)  # longer than the device's watchdog, with nothing new to send
    assert emu.stimulating and not emu.watchdog_tripped and emu.max_gap_s < 0.3
    assert stim.stats.keepalives >= 5
    with pytest.raises(InputError, match="expected 1 currents"):
        stim.set_currents((10.0, 10.0))


def test_close_sends_the_stop_and_waits_for_its_acknowledgement(io):
    stim, emu, _ = io
    stim.set_currents(20.0)
    time.sleep(0.1)
    assert emu.stimulating
    stim.close()
    assert stim.stop_acknowledged and emu.stop_acked and not emu.stimulating


def test_a_fault_stops_at_once_and_is_reported(io):
    stim, emu, _ = io
    stim.set_currents(20.0)
    time.sleep(0.1)
    emu.inject("electrode")
    end = time.monotonic() + 1.0
    while stim.fault is None and time.monotonic() < end:
        time.sleep(0.002)
    assert stim.fault is not None and stim.fault.kind == "electrode" and "channel 1" in stim.fault.detail
    assert not emu.stimulating and not stim.running
    stim.set_currents(20.0)  # after a fault nothing more is sent
    time.sleep(0.05)
    assert not emu.stimulating


def test_a_silent_device_fails_to_start_within_two_seconds():
    # silent from its start (injected after the start, the device may have sent its first Init already, and the
    # driver then fails on the next step: a race of the test, seen on a loaded machine)
    with RehaStim2Emulator(faults=[FaultSpec("silent")]) as emu:
        stim = StimulatorIO(RehaStim2(emu.port), SETTINGS, start_timeout_s=1.9)
        t0 = time.monotonic()
        from fesmpc.devices.base import DeviceFaultError

        with pytest.raises(DeviceFaultError, match="sent nothing|did not initialise"):
            stim.start()
        assert time.monotonic() - t0 < 2.0


def test_a_change_back_while_an_update_is_in_flight_is_still_sent():
    """The supervisor turns stimulation off while the device acknowledges the last command: the off must reach
    the device (it was lost when "changes only" compared against the last acknowledged value)."""
    with RehaStim2Emulator(ack_delay_s=0.02) as emu:  # 20 ms acknowledgements, like the device at its slowest
        stim = StimulatorIO(RehaStim2(emu.port), SETTINGS)
        stim.start()
        try:
            time.sleep(0.1)
            stim.set_currents(20.0)
            t = time.monotonic()
            while stim._pending and time.monotonic() - t < 1.0:  # the thread took it: the update is in flight
                time.sleep(0.0005)
            stim.set_currents(0.0)  # off, during the acknowledgement of 20 mA
            time.sleep(0.2)
            assert emu.current_mA[0] == 0.0 and [c[1][0] for c in emu.current_changes][-2:] == [20.0, 0.0]
            stim.set_currents(10.0)
            stim.set_currents(20.0)  # A -> B -> A within one period: the device ends at the last command
            time.sleep(0.2)
            assert emu.current_mA[0] == 20.0
        finally:
            stim.close()
        assert not emu.stimulating
