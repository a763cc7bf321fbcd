"""The P24 driver (fesmpc.devices.sciencemode4) against a minimal fake P24 on a pseudo-terminal.

The fake frames and checks its bytes with the ``science_mode_4`` library's own ``Protocol`` and ``Packet``
classes (it is a test double of the device, not of the driver) and decodes what the driver sent field by
field, so the pulse shape, the phase width, the period and the 0.5 mA current encoding are checked on the
wire.
"""

from __future__ import annotations

import os
import select
import threading
import time
import tty

import pytest
import science_mode_4.utils.serial_port_connection as sm4_serial
import serial
from science_mode_4 import (
    ChannelPoint,
    Commands,
    MidLevelChannelConfiguration,
    Packet,
    Protocol,
)
from science_mode_4.utils.byte_builder import ByteBuilder

from fesmpc.devices.base import (
    DeviceError,
    DeviceFaultError,
    StimulationSettings,
    StimulatorProtocol,
)
from fesmpc.devices.sciencemode4 import P24
from fesmpc.errors import InputError

SETTINGS = StimulationSettings(channels=(1, 3), pulse_width_us=250, frequency_hz=33.0, current_limit_mA=40.0)

# channel state codes in Ml_get_current_data (4 bits per channel)
OK, ELECTRODE, TIMEOUT, LOW_CURRENT = 0, 1, 2, 3


class FakeP24:
    """Answers the mid-level and general commands a P24 answers, on the master side of a pty."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self.silent: set[int] | None = set()  # commands not answered; None: answer nothing
        self.commands: list[int] = []
        self.updates: list[bytes] = []
        self.init_payloads: list[bytes] = []
        self.stim_status = 0
        self.results: dict[int, int] = {}  # command -> result byte of its acknowledgement
        self.channel_states = [OK] * 8
        self.current_data_result = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    # -- wire
    def _run(self) -> None:
        buf = b""
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.master], [], [], 0.01)
                if not ready:
                    continue
                buf += os.read(self.master, 4096)
            except OSError:
                return
            # stuffing keeps F0 and 0F out of a frame's inside: split on them
            while (start := buf.find(bytes([Protocol.START_BYTE]))) != -1 and (
                stop := buf.find(bytes([Protocol.STOP_BYTE]), start)
            ) != -1:
                frame, buf = buf[start : stop + 1], buf[stop + 1 :]
                assert Protocol.is_valid_packet_data(frame), f"invalid frame {frame.hex(' ')}"
                command, number, payload = Protocol.extract_packet_data(frame)
                self.commands.append(command)
                self._handle(command, number, payload)

    def _reply(self, command: int, number: int, data: bytes) -> None:
        packet = Packet()
        packet._command = command  # the library's Packet, framed by the library's Protocol
        packet.number = number
        packet.get_data = lambda: data
        os.write(self.master, Protocol.packet_to_bytes(packet))

    def _handle(self, command: int, number: int, payload: bytes) -> None:
        if self.silent is None or command in self.silent:
            return
        result = self.results.get(command, 0)
        if command == Commands.GET_STIM_STATUS:
            data = bytes([result, self.stim_status, 6])
        elif command == Commands.GET_DEVICE_ID:
            data = bytes([result]) + b"FAKE-P24-1"
        elif command == Commands.GET_EXTENDED_VERSION:
            data = bytes([result, 1, 2, 3, 4, 0, 0, 0, 0, 0, 0, 1, 1])
        elif command == Commands.MID_LEVEL_INIT:
            self.init_payloads.append(payload)
            data = bytes([result])
        elif command == Commands.MID_LEVEL_UPDATE:
            self.updates.append(payload)
            data = bytes([result])
        elif command == Commands.MID_LEVEL_GET_CURRENT_DATA:
            assert payload == bytes([4])  # data selection: the errors of all channels
            states = ByteBuilder()
            for index, state in enumerate(self.channel_states):
                states.set_bit_to_position(state, index * 4, 4)
            data = bytes([self.current_data_result, 4, 0xFF]) + states.get_bytes()
        elif command in (Commands.MID_LEVEL_STOP, Commands.LOW_LEVEL_STOP):
            data = bytes([result])
        else:
            raise AssertionError(f"unexpected command {command}")
        self._reply(command + 1, number, data)

    def unplug(self) -> None:
        """The device goes away: the pty hangs up (reads and writes on the port fail with EIO)."""
        self._stop.set()
        self._thread.join(1.0)
        os.close(self.master)
        self.master = -1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        for fd in (self.master, self.slave):
            if fd >= 0:
                os.close(fd)


def decode_update(payload: bytes) -> dict[int, dict]:
    """Decode an Ml_update payload (independently of the driver): library channel -> fields."""
    mask, pos, out = payload[0], 1, {}
    for channel in range(8):
        if not mask >> channel & 1:
            continue
        b0, b1, b2 = payload[pos : pos + 3]
        header = b1 << 8 | b2  # bytes 1 and 2 are swapped on the wire
        n_points = (b0 >> 4) + 1
        factor = 4 if header & 1 else 2
        points = []
        for k in range(n_points):
            word = int.from_bytes(payload[pos + 3 + 4 * k : pos + 7 + 4 * k], "big")
            points.append((word >> 20 & 0xFFF, word >> 10 & 0x3FF))  # (duration [us], current code)
        out[channel] = {
            "ramp": b0 & 0xF,
            "period_ms": (header >> 1) / factor,
            "points": points,
            "raw": payload[pos : pos + 3 + 4 * n_points],
        }
        pos += 3 + 4 * n_points
    assert pos == len(payload)
    return out


@pytest.fixture(autouse=True)
def no_library_reopen(monkeypatch):
    """The library's connection sleeps (3 s) before reopening the port after a serial error: never here."""
    calls = []

    class _Time:
        @staticmethod
        def sleep(s):
            calls.append(s)

    monkeypatch.setattr(sm4_serial, "time", _Time)
    yield
    assert calls == [], f"the library's sleep-and-reopen ran: {calls}"


@pytest.fixture
def fake():
    dev = FakeP24()
    yield dev
    dev.close()


@pytest.fixture
def p24(fake):
    drv = P24(fake.path)
    yield drv
    drv.close()


def test_p24_is_a_stimulator_protocol():
    drv = P24("/dev/does-not-exist")
    assert isinstance(drv, StimulatorProtocol)
    assert (drv.name, drv.current_step_mA, drv.watchdog_s, drv.ack_timeout_s) == ("P24", 0.5, 2.0, 0.1)


def test_initialise_sends_zero_biphasic_pulses(fake, p24):
    period = p24.initialise(SETTINGS)
    assert period == pytest.approx(0.030)  # 33 Hz: 30.3 ms, the nearest whole ms
    assert fake.commands == [
        Commands.GET_STIM_STATUS,
        Commands.GET_DEVICE_ID,
        Commands.GET_EXTENDED_VERSION,
        Commands.MID_LEVEL_INIT,
        Commands.MID_LEVEL_UPDATE,
    ]
    assert fake.init_payloads == [bytes([0])]  # do_stop_on_all_errors False by default
    assert p24.device_id == "FAKE-P24-1" and p24.firmware_version == "1.2.3"
    sent = decode_update(fake.updates[-1])
    assert sorted(sent) == [0, 2]  # channels 1 and 3 are the library's 0 and 2
    for ch in sent.values():
        assert ch["ramp"] == 0 and ch["period_ms"] == 30
        assert ch["points"] == [(250, 300), (250, 300)]  # 0 mA is code 300


def test_initialise_stops_a_device_left_running(fake, p24):
    fake.stim_status = 3  # MID_LEVEL_RUNNING
    p24.initialise(SETTINGS)
    assert fake.commands[:2] == [Commands.GET_STIM_STATUS, Commands.MID_LEVEL_STOP]


def test_update_sends_charge_balanced_pulses_in_half_mA_steps(fake, p24):
    p24.initialise(SETTINGS)
    p24.update((12.5, 40.0))
    sent = decode_update(fake.updates[-1])
    assert sent[0]["points"] == [(250, 325), (250, 275)]  # +12.5 mA then -12.5 mA: 2 * I + 300
    assert sent[2]["points"] == [(250, 380), (250, 220)]
    # the same bytes as the library's own encoding of that pulse
    expect = MidLevelChannelConfiguration(True, 0, 30, [ChannelPoint(250, 12.5), ChannelPoint(250, -12.5)])
    assert sent[0]["raw"] == expect.get_data()


def test_period_is_whole_ms_and_at_least_one(fake, p24):
    settings = StimulationSettings((2,), 200, 2000.0, 20.0)
    assert p24.initialise(settings) == pytest.approx(0.001)
    assert decode_update(fake.updates[-1])[1]["period_ms"] == 1


@pytest.mark.parametrize(
    "changes, field",
    [
        ({"channels": (0,)}, "channels"),
        ({"channels": (9,)}, "channels"),
        ({"channels": (1, 1)}, "channels"),
        ({"channels": ()}, "channels"),
        ({"pulse_width_us": 0}, "pulse_width_us"),
        ({"pulse_width_us": 4096}, "pulse_width_us"),
        ({"pulse_width_us": 250.5}, "pulse_width_us"),
        ({"frequency_hz": 0.4}, "frequency_hz"),
        ({"frequency_hz": 2001.0}, "frequency_hz"),
        ({"frequency_hz": float("nan")}, "frequency_hz"),
        ({"current_limit_mA": 0.0}, "current_limit_mA"),
        ({"current_limit_mA": 130.5}, "current_limit_mA"),
        ({"pulse_width_us": 600, "frequency_hz": 1000.0}, "pulse_width_us"),
    ],
)
def test_bad_settings_name_the_field_and_send_nothing(changes, field):
    settings = StimulationSettings(**{**SETTINGS.__dict__, **changes})
    drv = P24("/dev/does-not-exist")
    with pytest.raises(InputError, match=rf"`{field}` must .*(\[|\().*\]"):
        drv.initialise(settings)


@pytest.mark.parametrize(
    "currents, match",
    [
        ((40.5, 0.0), r"`currents_mA\[0\]` \(channel 1\) must be in \[0, 40\] mA"),
        ((10.0, 12.25), r"`currents_mA\[1\]` \(channel 3\) .* 0.5 mA steps"),
        ((-1.0, 0.0), r"currents_mA\[0\]"),
        ((float("nan"), 0.0), r"currents_mA\[0\]"),
        ((1.0,), r"one current per channel"),
    ],
)
def test_update_refuses_what_the_caller_should_not_send(fake, p24, currents, match):
    p24.initialise(SETTINGS)
    sent = len(fake.updates)
    with pytest.raises(InputError, match=match):
        p24.update(currents)
    assert len(fake.updates) == sent


def test_update_and_keep_alive_before_initialise_refused(p24):
    with pytest.raises(DeviceError, match="before initialise"):
        p24.update((0.0, 0.0))
    with pytest.raises(DeviceError, match="before initialise"):
        p24.keep_alive()


def test_keep_alive_ok(fake, p24):
    p24.initialise(SETTINGS)
    p24.update((20.0, 20.0))
    p24.keep_alive()
    assert fake.commands[-1] == Commands.MID_LEVEL_GET_CURRENT_DATA


@pytest.mark.parametrize(
    "state, kind, words",
    [
        (ELECTRODE, "electrode", "electrode error on channel 3"),
        (TIMEOUT, "pulse_timeout", "pulse timeout on channel 3"),
        (LOW_CURRENT, "low_current", "low current on channel 3 (commanded 20 mA)"),
    ],
)
@pytest.mark.parametrize("overall", [0, 1])  # the device may also flag the whole answer
def test_keep_alive_maps_channel_states(fake, p24, state, kind, words, overall):
    p24.initialise(SETTINGS)
    p24.update((20.0, 20.0))
    fake.channel_states[2] = state
    fake.current_data_result = {0: 0, 1: {ELECTRODE: 10, TIMEOUT: 16, LOW_CURRENT: 28}[state]}[overall]
    with pytest.raises(DeviceFaultError) as exc:
        p24.keep_alive()
    assert exc.value.fault.kind == kind
    assert exc.value.fault.channel == 3
    assert exc.value.fault.detail == f"P24 on {fake.path}: {words}"


def test_low_current_trusted_only_from_15_mA(fake, p24):
    p24.initialise(SETTINGS)
    p24.update((14.5, 0.0))
    fake.channel_states[0] = LOW_CURRENT
    fake.current_data_result = 28  # PULSE_LOW_CURRENT_ERROR
    p24.keep_alive()  # below the detection threshold: not a fault
    p24.update((15.0, 0.0))  # states pulled just now: this update does not pull them
    with pytest.raises(DeviceFaultError) as exc:
        p24.keep_alive()
    assert exc.value.fault.kind == "low_current" and exc.value.fault.channel == 1


def test_states_of_unused_channels_ignored_and_unexplained_results_not(fake, p24):
    p24.initialise(SETTINGS)
    fake.channel_states[7] = ELECTRODE
    fake.current_data_result = 10
    p24.keep_alive()  # channel 8 is not stimulated
    fake.channel_states[7] = OK
    with pytest.raises(DeviceFaultError) as exc:
        p24.keep_alive()  # ELECTRODE_ERROR that no channel explains
    assert exc.value.fault.kind == "electrode" and exc.value.fault.channel is None
    fake.current_data_result = 1  # TRANSFER_ERROR
    with pytest.raises(DeviceFaultError) as exc:
        p24.keep_alive()
    assert exc.value.fault.kind == "error_ack" and "TRANSFER_ERROR" in exc.value.fault.detail


def test_update_pulls_states_when_keep_alives_are_starved(fake, p24):
    """A caller that updates every period never needs a keep-alive: the update pulls the states itself."""
    p24.initialise(SETTINGS)
    p24.update((5.0, 5.0))  # first update: the states were never pulled, so pulled now
    assert fake.commands[-2:] == [Commands.MID_LEVEL_UPDATE, Commands.MID_LEVEL_GET_CURRENT_DATA]
    n = fake.commands.count(Commands.MID_LEVEL_GET_CURRENT_DATA)
    p24.update((6.0, 6.0))  # states fresh: no pull
    assert fake.commands.count(Commands.MID_LEVEL_GET_CURRENT_DATA) == n
    fake.channel_states[2] = ELECTRODE
    time.sleep(P24.state_pull_s)
    with pytest.raises(DeviceFaultError) as exc:
        p24.update((7.0, 7.0))
    assert exc.value.fault.kind == "electrode" and exc.value.fault.channel == 3


def test_error_ack_on_update(fake, p24):
    p24.initialise(SETTINGS)
    fake.results[Commands.MID_LEVEL_UPDATE] = 2  # PARAMETER_ERROR
    with pytest.raises(DeviceFaultError) as exc:
        p24.update((1.0, 1.0))
    assert exc.value.fault.kind == "error_ack" and "PARAMETER_ERROR" in exc.value.fault.detail


def test_stop_acknowledged_then_commanding_refused(fake, p24):
    p24.initialise(SETTINGS)
    p24.update((10.0, 10.0))
    p24.stop()
    assert fake.commands[-1] == Commands.MID_LEVEL_STOP
    with pytest.raises(DeviceError):
        p24.update((10.0, 10.0))
    assert p24.initialise(SETTINGS) == pytest.approx(0.030)  # and it can start again
    fake.results[Commands.MID_LEVEL_STOP] = 1
    with pytest.raises(DeviceFaultError) as exc:
        p24.stop()
    assert exc.value.fault.kind == "error_ack"


@pytest.mark.parametrize("call", ["update", "keep_alive", "stop"])
def test_silent_device_raises_no_ack_within_the_deadline(fake, p24, call):
    p24.initialise(SETTINGS)
    fake.silent = None
    t0 = time.monotonic()
    with pytest.raises(DeviceFaultError) as exc:
        p24.update((1.0, 1.0)) if call == "update" else getattr(p24, call)()
    elapsed = time.monotonic() - t0
    assert exc.value.fault.kind == "no_ack"
    what = {"update": "Ml_update", "keep_alive": "Ml_get_current_data", "stop": "Ml_stop"}[call]
    assert exc.value.fault.detail == f"P24 on {fake.path} did not answer {what} within 100 ms"
    assert 0.09 <= elapsed < 0.2
    fake.silent = set()  # it answers again: the next call works (no leftover task stole the answer)
    p24.stop()


def test_silent_at_initialise(fake, p24):
    fake.silent = None
    t0 = time.monotonic()
    with pytest.raises(DeviceFaultError, match="did not answer GetStimStatus within 100 ms"):
        p24.initialise(SETTINGS)
    assert time.monotonic() - t0 < 0.2


def test_unplugged_device_is_a_port_fault_without_the_library_reopen(fake, p24):
    p24.initialise(SETTINGS)
    fake.unplug()
    t0 = time.monotonic()
    with pytest.raises(DeviceFaultError) as exc:
        p24.update((1.0, 1.0))
    assert exc.value.fault.kind == "port"
    assert time.monotonic() - t0 < 0.2
    with pytest.raises(DeviceFaultError) as exc:
        p24.poll()
    assert exc.value.fault.kind == "port"
    with pytest.raises(DeviceFaultError) as exc:
        p24.stop()
    assert exc.value.fault.kind == "port"


def test_serial_exception_on_read_raises_at_once(fake, p24, monkeypatch):
    """The library's path that sleeps 3 s and reopens (a SerialException while reading)."""
    p24.initialise(SETTINGS)

    def broken(self):
        raise serial.SerialException("ClearCommError failed")

    monkeypatch.setattr(serial.Serial, "in_waiting", property(broken))
    t0 = time.monotonic()
    with pytest.raises(DeviceFaultError) as exc:
        p24.keep_alive()
    assert exc.value.fault.kind == "port" and "ClearCommError" in exc.value.fault.detail
    assert time.monotonic() - t0 < 0.2


def test_missing_port_is_a_port_fault():
    drv = P24("/dev/does-not-exist-p24")
    with pytest.raises(DeviceFaultError) as exc:
        drv.initialise(SETTINGS)
    assert exc.value.fault.kind == "port" and "could not open" in exc.value.fault.detail
    with pytest.raises(DeviceFaultError) as exc:
        drv.stop()  # the stop cannot be sent: reported, not silently skipped
    assert exc.value.fault.kind == "port"
    drv.close()


def test_poll_is_a_cheap_port_check(fake, p24):
    p24.poll()  # not open yet: nothing to check
    p24.initialise(SETTINGS)
    n = len(fake.commands)
    t0 = time.monotonic()
    for _ in range(100):
        p24.poll()
    assert time.monotonic() - t0 < 0.05
    assert len(fake.commands) == n  # sends nothing


def test_one_thread_owns_the_port(fake, p24):
    p24.initialise(SETTINGS)
    errors = []

    def other():
        try:
            p24.keep_alive()
        except DeviceError as err:
            errors.append(err)

    t = threading.Thread(target=other)
    t.start()
    t.join(1.0)
    assert len(errors) == 1 and "one thread must own the port" in str(errors[0])


def test_close_is_idempotent(fake, p24):
    p24.initialise(SETTINGS)
    p24.stop()
    p24.close()
    p24.close()
    p24.poll()  # closed and not running: nothing to check


@pytest.mark.parametrize("bad", [0.0, 0.001, 5.0, float("nan")])
def test_bad_ack_timeout(bad):
    with pytest.raises(InputError, match=r"`ack_timeout_s` must be in \[0.01, 1\] s"):
        P24("/dev/x", ack_timeout_s=bad)


def test_every_layer_reads_through_the_strict_frame_check():
    """The device and each of its layers take answers only through the buffer that checks length and escapes."""
    from fesmpc.devices.sciencemode4_link import _StrictPacketBuffer

    p24 = P24("/dev/null-not-opened")
    d = p24._device
    buffers = {id(d._packet_buffer)} | {
        id(layer._packet_buffer) for layer in (d._layer_general, d._layer_mid_level, d._layer_low_level)
    }
    assert len(buffers) == 1 and isinstance(d._packet_buffer, _StrictPacketBuffer)
