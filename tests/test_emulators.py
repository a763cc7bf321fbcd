"""The RehaStim 2 and P24 emulators, driven with frames built here from the specifications (tests/framecheck.py)
and, for the P24, with the ``science-mode-4`` package itself through the pty."""

from __future__ import annotations

import asyncio
import itertools
import logging
import os
import threading
import time

import pytest
import serial

from fesmpc.devices.emulators import FaultSpec, P24Emulator, RehaStim2Emulator
from framecheck import (
    check_sm2_frame,
    check_sm4_frame,
    make_sm2_frame,
    make_sm4_frame,
    split_frames,
)

# ScienceMode2 command numbers (protocol description v1.24, section 3)
INIT, INIT_ACK, UNKNOWN, WATCHDOG, GET_MODE = 1, 2, 3, 4, 10
INIT_CLM, START_CLM, STOP_CLM, STIM_ERROR = 30, 32, 34, 38
# ScienceMode4 command numbers (science-mode-4's Commands)
ML_INIT, ML_UPDATE, ML_STOP, ML_DATA, STIM_STATUS = 30, 32, 34, 36, 62


class Wire:
    """The PC's end: the emulator's port opened with pyserial, frames read with a deadline."""

    def __init__(self, port: str) -> None:
        self.ser = serial.Serial(port, timeout=0.005)
        self.buf = b""
        self.noise = b""

    def send(self, frame: bytes) -> None:
        self.ser.write(frame)
        self.ser.flush()

    def frames(self, n: int = 1, timeout: float = 0.3) -> list[bytes]:
        out: list[bytes] = []
        deadline = time.monotonic() + timeout
        while len(out) < n and time.monotonic() < deadline:
            pieces, noise, self.buf = split_frames(self.buf + self.ser.read(max(self.ser.in_waiting, 1)))
            out += pieces
            self.noise += noise
        return out

    def close(self) -> None:
        self.ser.close()


# ------------------------------------------------------------------------------------------- RehaStim 2
def sm2_request(wire: Wire, number: int, command: int, data: bytes = b"", timeout: float = 0.3):
    wire.send(make_sm2_frame(number, command, data))
    got = wire.frames(1, timeout)
    return check_sm2_frame(got[0]) if got else None


def clm_init(channels=(1,), main_ms: float = 20.0, lff: int = 0, low=()) -> bytes:
    coded = round((main_ms - 1.0) / 0.5)
    mask = sum(1 << (c - 1) for c in channels)
    return bytes((lff, mask, sum(1 << (c - 1) for c in low), 13, coded >> 8, coded & 0xFF, 0))


def clm_start(*pulses: tuple[int, int]) -> bytes:
    return b"".join(bytes((0, pw >> 8, pw & 0xFF, mA)) for pw, mA in pulses)


def s8(value: int) -> int:
    return value & 0xFF


def sm2_connect(emu: RehaStim2Emulator, wire: Wire) -> None:
    frames = wire.frames(1, 0.3)
    number, command, data = check_sm2_frame(frames[0])
    assert command == INIT and len(data) == 1
    wire.send(make_sm2_frame(number, INIT_ACK, b"\x00"))
    deadline = time.monotonic() + 0.3
    while not emu.connected and time.monotonic() < deadline:
        time.sleep(0.002)
    assert emu.connected


@pytest.fixture
def sm2():
    pulses: list[tuple[float, tuple[float, ...]]] = []
    emu = RehaStim2Emulator(watchdog_s=30.0, first_init_s=0.05, on_pulse=lambda t, c: pulses.append((t, c)))
    emu.start()
    wire = Wire(emu.port)
    sm2_connect(emu, wire)
    emu.test_pulses = pulses  # type: ignore[attr-defined]
    yield emu, wire
    wire.close()
    emu.stop()


def test_sm2_init_repeats_every_500_ms_and_commands_wait_for_init_ack():
    with RehaStim2Emulator(first_init_s=0.05) as emu:
        wire = Wire(emu.port)
        first = wire.frames(1, 0.2)
        assert first and time.monotonic() - emu.t_start_s < 0.1
        n0, c0, d0 = check_sm2_frame(first[0])
        assert (c0, d0) == (INIT, b"\x01")
        assert sm2_request(wire, 7, GET_MODE, timeout=0.1) is None  # ignored before InitAck
        second = wire.frames(1, 0.6)  # the next Init, about 500 ms after the first
        n1, c1, _ = check_sm2_frame(second[0])
        assert c1 == INIT and n1 == (n0 + 1) & 0xFF
        inits = [s.t_s for s in emu.sent]
        assert 0.45 < inits[1] - inits[0] < 0.6
        wire.send(make_sm2_frame(n1, INIT_ACK, b"\x00"))
        # a packet number equal to the stop byte must travel stuffed, and is echoed
        assert sm2_request(wire, 0x0F, GET_MODE) == (0x0F, GET_MODE + 1, b"\x00\x00")
        assert emu.connected and emu.ignored_before_init == 1
        assert b"\x81\x5a" in emu.frames[-1].raw and all(f.valid for f in emu.frames)
        wire.close()


def test_sm2_channel_list_mode_acks_modes_parameters_and_pulses(sm2):
    emu, wire = sm2
    assert sm2_request(wire, 1, START_CLM, clm_start((200, 20))) == (1, START_CLM + 1, bytes((s8(-3),)))
    for bad in (clm_init(lff=8), clm_init()[:6], clm_init(main_ms=5.0), bytes((0, 0, 0, 13, 0, 38, 0))):
        assert sm2_request(wire, 2, INIT_CLM, bad) == (2, INIT_CLM + 1, bytes((s8(-2),)))
    assert sm2_request(wire, 3, INIT_CLM, clm_init((1, 3), main_ms=20.0)) == (3, INIT_CLM + 1, b"\x00")
    assert emu.mode == "initialised" and emu.active_channels == (1, 3)
    assert emu.main_interval_s == pytest.approx(0.020)
    assert sm2_request(wire, 4, INIT_CLM, clm_init()) == (4, INIT_CLM + 1, bytes((s8(-3),)))  # not in start mode
    for bad in (clm_start((200, 20)), clm_start((200, 20), (501, 10)), clm_start((200, 131), (200, 10))):
        assert sm2_request(wire, 5, START_CLM, bad) == (5, START_CLM + 1, bytes((s8(-2),)))
    assert not emu.stimulating
    assert sm2_request(wire, 6, START_CLM, clm_start((200, 21), (10, 30))) == (6, START_CLM + 1, b"\x00")
    time.sleep(0.1)
    assert emu.stimulating and emu.mode == "started"
    assert emu.current_mA[:3] == (20.0, 0.0, 30.0)  # 21 mA rounded down to the 2 mA step
    assert emu.pulse_width_us[:3] == (200, 0, 20)  # below 20 us the device gives 20 us
    t_update = time.monotonic()
    assert sm2_request(wire, 7, START_CLM, clm_start((300, 40), (300, 0))) == (7, START_CLM + 1, b"\x00")
    time.sleep(0.06)
    assert sm2_request(wire, 8, GET_MODE) == (8, GET_MODE + 1, b"\x00\x02")
    assert sm2_request(wire, 9, STOP_CLM) == (9, STOP_CLM + 1, b"\x00")
    assert emu.stop_acked and not emu.stimulating and emu.mode == "start" and emu.current_mA == (0.0,) * 8
    # after a stop, the channel list must be initialised again
    assert sm2_request(wire, 10, START_CLM, clm_start((200, 20), (200, 20))) == (10, START_CLM + 1, bytes((s8(-3),)))
    pulses = emu.pulse_times
    gaps = [b - a for a, b in itertools.pairwise(pulses)]
    assert len(pulses) >= 6 and all(g == pytest.approx(0.020, abs=1e-9) for g in gaps)
    changes = emu.current_changes
    assert all(t in pulses for t, _ in changes[:-1])  # the current changes only at pulses ...
    assert changes[-1][1] == (0.0,) * 8  # ... and stops at the stop
    update_pulse = next(t for t, c in changes if c[0] == 40.0)
    assert 0.0 < update_pulse - t_update <= 0.020 + 0.005  # the update took effect at the next pulse
    assert emu.delivered_mA(update_pulse - 1e-6)[0] == 20.0 and emu.delivered_mA(update_pulse)[0] == 40.0
    assert [t for t, _ in emu.test_pulses] == pulses  # on_pulse at every pulse


def test_sm2_header_fields_that_go_on_the_wire_as_a_raw_start_or_stop_byte(sm2):
    # CRC 0x5A is sent as 81 0F and 0xA5 as 81 F0: the byte after an escape is literal, the frame goes on
    emu, wire = sm2
    numbers = {}
    for number in range(256):
        crc_on_wire = make_sm2_frame(number, GET_MODE)[2]
        if crc_on_wire in (0x0F, 0xF0):
            numbers.setdefault(crc_on_wire, number)
    assert set(numbers) == {0x0F, 0xF0}
    for number in numbers.values():
        assert sm2_request(wire, number, GET_MODE) == (number, GET_MODE + 1, b"\x00\x00")
    assert all(f.valid for f in emu.frames)


def test_sm2_transfer_errors_unknown_command_and_counters(sm2):
    emu, wire = sm2
    good = bytearray(make_sm2_frame(11, GET_MODE))
    bad_crc = bytes(good[:2] + bytes((good[2] ^ 0x01,)) + good[3:])
    wire.send(bad_crc)
    assert check_sm2_frame(wire.frames(1)[0]) == (11, GET_MODE + 1, bytes((s8(-1),)))
    bad_len = bytes(good[:4] + bytes((good[4] ^ 0x01,)) + good[5:])
    wire.send(bad_len)
    assert check_sm2_frame(wire.frames(1)[0]) == (11, GET_MODE + 1, bytes((s8(-1),)))
    wire.send(b"\xf0\x81\x55\x81\x57\x0b\x81\x00\x0f")  # an escape of a plain byte
    assert wire.frames(1, 0.1) == []
    assert sm2_request(wire, 12, 99) == (12, UNKNOWN, bytes((99,)))
    assert sm2_request(wire, 13, WATCHDOG, timeout=0.1) is None  # the watchdog command is not answered
    assert (emu.bad_crc, emu.bad_length, emu.bad_escape) == (1, 1, 1)
    with pytest.raises(AssertionError, match="CRC"):
        check_sm2_frame(bad_crc)
    with pytest.raises(AssertionError, match="LEN"):
        check_sm2_frame(bad_len)


def test_sm2_watchdog_trips_1_2_s_after_the_last_valid_packet():
    with RehaStim2Emulator(first_init_s=0.05) as emu:
        wire = Wire(emu.port)
        sm2_connect(emu, wire)
        assert sm2_request(wire, 1, INIT_CLM, clm_init()) == (1, INIT_CLM + 1, b"\x00")
        assert sm2_request(wire, 2, START_CLM, clm_start((200, 20))) == (2, START_CLM + 1, b"\x00")
        for number in range(3, 7):  # fed every 0.4 s for 1.6 s: no trip
            time.sleep(0.4)
            wire.send(make_sm2_frame(number, WATCHDOG))
        time.sleep(0.05)
        assert emu.stimulating and not emu.watchdog_tripped
        # the emulator measured the gaps it was fed (0.4 s; a loaded machine's sleep may run long, never past
        # the 1.2 s watchdog's trip, which the assertion above would have seen)
        assert 0.38 < emu.max_gap_s < 1.0
        last = emu.last_valid_s
        init = wire.frames(1, 1.5)  # then silence: the device stops, resets and sends Init again
        assert check_sm2_frame(init[0])[1] == INIT
        t_init = emu.sent[-1].t_s
        assert emu.watchdog_tripped and not emu.stimulating and not emu.connected and emu.mode == "start"
        assert 1.2 <= t_init - last < 1.35  # (a loaded machine may wake the device thread late)
        assert emu.current_changes[-1] == (pytest.approx(last + 1.2), (0.0,) * 8)
        assert max(emu.pulse_times) <= last + 1.2
        assert sm2_request(wire, 7, GET_MODE, timeout=0.1) is None  # commands wait for a new InitAck
        wire.close()


@pytest.mark.parametrize("kind, code", [("electrode", -2), ("emergency_switch", -1), ("module", -3)])
def test_sm2_stimulation_errors_are_pushed_and_stop(sm2, kind, code):
    emu, wire = sm2
    assert sm2_request(wire, 1, INIT_CLM, clm_init()) == (1, INIT_CLM + 1, b"\x00")
    assert sm2_request(wire, 2, START_CLM, clm_start((200, 20))) == (2, START_CLM + 1, b"\x00")
    time.sleep(0.05)
    emu.inject(kind)
    frames = wire.frames(1, 0.1)
    number, command, data = check_sm2_frame(frames[0])
    assert (command, data) == (STIM_ERROR, bytes((s8(code),)))
    assert number == emu.inits_sent  # the device's own counter, after its Init packets
    assert not emu.stimulating and emu.mode == "start" and emu.current_mA == (0.0,) * 8
    t_error, sent_code = emu.stim_errors[-1]
    assert sent_code == code and t_error == pytest.approx(max(emu.pulse_times) + 0.020)  # at the next pulse slot
    assert sm2_request(wire, 3, START_CLM, clm_start((200, 20))) == (3, START_CLM + 1, bytes((s8(-3),)))


def test_sm2_answer_faults_on_the_wire(sm2):
    emu, wire = sm2
    emu.inject("error_ack", code=-8)
    assert sm2_request(wire, 1, INIT_CLM, clm_init()) == (1, INIT_CLM + 1, bytes((s8(-8),)))
    assert emu.mode == "start"  # refused, not acted on
    emu.inject("late_ack", delay_s=0.3)
    t0 = time.monotonic()
    assert sm2_request(wire, 2, INIT_CLM, clm_init(), timeout=0.6) == (2, INIT_CLM + 1, b"\x00")
    assert 0.3 <= time.monotonic() - t0 < 0.4
    emu.inject("garbled")
    wire.noise = b""
    wire.send(make_sm2_frame(3, GET_MODE))
    bad, real = wire.frames(2)
    assert len(wire.noise) >= 3 and b"\xf0" not in wire.noise and b"\x0f" not in wire.noise
    with pytest.raises(AssertionError, match="CRC"):
        check_sm2_frame(bad)
    assert check_sm2_frame(real) == (3, GET_MODE + 1, b"\x00\x01")
    emu.inject("no_ack")
    assert sm2_request(wire, 4, START_CLM, clm_start((200, 20)), timeout=0.15) is None
    assert emu.stimulating  # acted on, not answered
    assert sm2_request(wire, 5, STOP_CLM, timeout=0.1) is None
    assert not emu.stimulating and not emu.stop_acked
    emu.clear_faults()
    emu.inject("silent")
    assert sm2_request(wire, 6, GET_MODE, timeout=0.1) is None
    assert emu.frames[-1].ignored and emu.frames[-1].valid and emu.suppressed == 2
    with pytest.raises(ValueError, match="unknown fault kind"):
        emu.inject("low_current")


# ------------------------------------------------------------------------------------------------ P24
def sm4_request(wire: Wire, command: int, number: int, data: bytes = b"", timeout: float = 0.3):
    wire.send(make_sm4_frame(command, number, data))
    got = wire.frames(1, timeout)
    return check_sm4_frame(got[0]) if got else None


def ml_channel(period_ms: int, current_mA: float, width_us: int = 200, ramp: int = 0) -> bytes:
    points = [(width_us, current_mA), (width_us, -current_mA)]
    head = bytes((ramp | (len(points) - 1) << 4,)) + ((period_ms * 2) << 1).to_bytes(2, "big")
    return head + b"".join((d << 20 | round(2 * c + 300) << 10).to_bytes(4, "big") for d, c in points)


def test_p24_mid_level_by_hand():
    with P24Emulator(watchdog_s=30.0) as emu:
        wire = Wire(emu.port)
        assert sm4_request(wire, STIM_STATUS, 1) == (STIM_STATUS + 1, 1, b"\x00\x00\x00")
        update = b"\x05" + ml_channel(20, 20.5) + ml_channel(50, 10)  # channels 1 and 3
        assert sm4_request(wire, ML_UPDATE, 2, update) == (ML_UPDATE + 1, 2, b"\x07")  # not initialised
        assert sm4_request(wire, ML_INIT, 3, b"\x00") == (ML_INIT + 1, 3, b"\x00")
        assert sm4_request(wire, ML_UPDATE, 4, update[:-1]) == (ML_UPDATE + 1, 4, b"\x02")  # length
        assert sm4_request(wire, ML_UPDATE, 5, b"\x01" + ml_channel(20, 131)) == (ML_UPDATE + 1, 5, b"\x02")
        t_on = time.monotonic()
        assert sm4_request(wire, ML_UPDATE, 63, update) == (ML_UPDATE + 1, 63, b"\x00")
        time.sleep(0.12)
        assert sm4_request(wire, ML_DATA, 6, b"\x04") == (ML_DATA + 1, 6, b"\x00\x04\x05\x00\x00\x00\x00")
        assert emu.current_mA[:3] == (20.5, 0.0, 10.0) and emu.stim_status == 3
        assert emu.periods_s == {1: pytest.approx(0.020), 3: pytest.approx(0.050)}
        emu.inject("electrode", channel=3)
        time.sleep(0.06)
        # states: 4 bits a channel, channel 1 in the low nibble of the first byte, channel 3 in the low nibble
        # of the second
        assert sm4_request(wire, ML_DATA, 7, b"\x04") == (ML_DATA + 1, 7, b"\x00\x04\x01\x00\x01\x00\x00")
        assert emu.current_mA[:3] == (20.5, 0.0, 0.0)
        assert sm4_request(wire, 500, 8) == (67, 8, bytes((11,)))
        assert sm4_request(wire, ML_STOP, 9) == (ML_STOP + 1, 9, b"\x00")
        assert emu.stop_acked and not emu.stimulating and emu.current_mA == (0.0,) * 8
        pulses = set(emu.pulse_times)
        assert min(pulses) - t_on < 0.02
        changes = emu.current_changes
        for (_, before), (t, after) in itertools.pairwise(changes):
            if any(a != b and a != 0.0 for a, b in zip(after, before)):
                assert t in pulses  # a current rises or changes only at a pulse of its channel
        wire.close()


def test_p24_driven_by_science_mode_4():
    import science_mode_4 as sm4  # a dependency of fesmpc

    logging.getLogger().setLevel(logging.WARNING)
    seen: list[float] = []

    async def session(emu: P24Emulator) -> None:
        conn = sm4.SerialPortConnection(emu.port)
        conn.open()
        try:
            device = sm4.DeviceP24(conn)
            await asyncio.wait_for(device.initialize(), 1.0)
            assert device.get_layer_general().device_id == "EMUP240001"
            mid = device.get_layer_mid_level()
            await asyncio.wait_for(mid.init(False), 0.5)
            points = [sm4.ChannelPoint(250, 15.5), sm4.ChannelPoint(250, -15.5)]
            config = [sm4.MidLevelChannelConfiguration(True, 3, 25, points)]
            await asyncio.wait_for(mid.update(config), 0.5)
            await asyncio.sleep(0.1)
            data = await asyncio.wait_for(mid.get_current_data(), 0.5)
            assert data.is_stimulation_active_per_channel[0] and emu.current_mA[0] == 15.5
            assert emu.periods_s == {1: pytest.approx(0.025)} and emu.pulse_width_us == {1: 500}
            emu.inject("error_ack", code=21)
            with pytest.raises(sm4.ProtocolError, match="BUSY"):
                await asyncio.wait_for(mid.get_current_data(), 0.5)
            emu.inject("late_ack", delay_s=0.3)
            t0 = time.monotonic()
            await asyncio.wait_for(mid.get_current_data(), 1.0)
            assert 0.3 <= time.monotonic() - t0 < 0.45
            emu.inject("garbled")
            await asyncio.wait_for(mid.get_current_data(), 0.5)  # the library skips the bad frame
            emu.inject("low_current", channel=1)
            await asyncio.sleep(0.05)
            data = await asyncio.wait_for(mid.get_current_data(), 0.5)
            assert data.channel_error[0] == sm4.ResultAndError.PULSE_LOW_CURRENT_ERROR
            assert not data.is_stimulation_active_per_channel[0] and emu.current_mA[0] == 0.0
            emu.inject("no_ack")
            with pytest.raises(asyncio.TimeoutError):
                await asyncio.wait_for(mid.stop(), 0.2)
            assert not emu.stop_acked and emu.stim_status == 0  # acted on, not answered
            emu.clear_faults()
            await asyncio.wait_for(mid.init(True), 0.5)
            await asyncio.wait_for(mid.stop(), 0.5)
            assert emu.stop_acked
        finally:
            conn.close()

    with P24Emulator(watchdog_s=30.0, on_pulse=lambda t, c: seen.append(t)) as emu:
        asyncio.run(session(emu))
        frames = emu.frames
    assert len(frames) >= 12 and all(f.valid for f in frames)
    commands = [check_sm4_frame(f.raw)[0] for f in frames]
    assert commands[:3] == [STIM_STATUS, 52, 68]  # what initialize() sends
    assert seen and seen == [t for t in seen if t in set(emu.pulse_times)]
    gaps = emu.max_gap_s
    assert 0.0 < gaps < 1.0


def test_p24_stops_by_itself_2_s_after_the_last_packet():
    with P24Emulator() as emu:
        wire = Wire(emu.port)
        assert sm4_request(wire, ML_INIT, 1, b"\x00") == (ML_INIT + 1, 1, b"\x00")
        assert sm4_request(wire, ML_UPDATE, 2, b"\x01" + ml_channel(20, 20)) == (ML_UPDATE + 1, 2, b"\x00")
        last = emu.last_valid_s
        time.sleep(1.9)
        assert emu.stimulating and not emu.watchdog_tripped
        time.sleep(0.2)
        assert emu.watchdog_tripped and not emu.stimulating and emu.stim_status == 0
        assert max(emu.pulse_times) <= last + 2.0
        assert emu.current_changes[-1] == (pytest.approx(last + 2.0), (0.0,) * 8)
        assert sm4_request(wire, ML_UPDATE, 3, b"\x01" + ml_channel(20, 20)) == (ML_UPDATE + 1, 3, b"\x07")
        wire.close()


def test_p24_silent_answers_nothing_and_its_watchdog_still_runs():
    with P24Emulator(watchdog_s=0.3, faults=[FaultSpec("silent", after_s=0.2)]) as emu:
        wire = Wire(emu.port)
        assert sm4_request(wire, ML_INIT, 1, b"\x00") == (ML_INIT + 1, 1, b"\x00")
        assert sm4_request(wire, ML_UPDATE, 2, b"\x01" + ml_channel(20, 20)) == (ML_UPDATE + 1, 2, b"\x00")
        time.sleep(0.2)
        for number in range(3, 8):
            assert sm4_request(wire, ML_DATA, number, b"\x04", timeout=0.1) is None
        assert emu.watchdog_tripped and not emu.stimulating
        assert all(f.ignored for f in emu.frames[2:]) and len(emu.frames) == 7
        wire.close()


# ------------------------------------------------------------------------------------------ both
def test_framecheck_names_what_is_wrong():
    good = make_sm2_frame(0x0F, 0x81, b"\xf0")
    assert check_sm2_frame(good) == (0x0F, 0x81, b"\xf0")
    raw_stop = good[:5] + b"\x0f" + good[7:]
    with pytest.raises(AssertionError, match="raw 0x0F"):
        check_sm2_frame(raw_stop)
    with pytest.raises(AssertionError, match="not sent stuffed"):
        check_sm2_frame(b"\xf0\x00" + good[2:])
    with pytest.raises(AssertionError, match="needs no escape"):
        check_sm2_frame(good[:5] + b"\x81\x00" + good[5:])
    with pytest.raises(AssertionError, match="stop byte"):
        check_sm2_frame(good[:-1] + b"\x00")
    frame = make_sm4_frame(36, 15, b"\x04")
    assert check_sm4_frame(frame) == (36, 15, b"\x04")
    with pytest.raises(AssertionError, match="LEN is 14"):
        check_sm4_frame(frame[:4] + bytes((frame[4] ^ 0x03,)) + frame[5:])
    with pytest.raises(AssertionError, match="CRC-16"):
        check_sm4_frame(frame[:8] + bytes((frame[8] ^ 0x01,)) + frame[9:])


def _fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def test_emulators_stop_cleanly_without_leaking_threads_or_fds():
    before_fds, before_threads = _fds(), set(threading.enumerate())
    for cls in (RehaStim2Emulator, P24Emulator):
        emu = cls()
        emu.start()
        wire = Wire(emu.port)
        wire.close()
        assert emu.running
        emu.stop()
        emu.stop()  # twice is fine
        assert not emu.running
        with pytest.raises(RuntimeError):
            emu.start()
    assert set(threading.enumerate()) <= before_threads
    assert _fds() == before_fds


def test_max_gap_s_is_the_longest_gap_between_valid_packets():
    with P24Emulator(watchdog_s=30.0) as emu:
        wire = Wire(emu.port)
        frame = make_sm4_frame(STIM_STATUS, 1)
        for pause in (0.05, 0.25, 0.1):
            wire.send(frame)
            time.sleep(pause)
        wire.send(frame[:-3] + b"\x00\x00\x0f")  # an invalid frame does not count
        time.sleep(0.05)
        wire.send(frame)
        time.sleep(0.05)
        assert emu.max_gap_s == pytest.approx(0.25, abs=0.03)
        assert len(emu.frames) == 5 and emu.bad_crc == 1
        emu.clear_record()
        assert emu.max_gap_s == 0.0
        wire.close()


def test_the_device_record_is_bounded_and_keeps_the_whole_runs_figures():
    import math

    from fesmpc.devices.emulators._records import DeviceRecord, ReceivedFrame, SentFrame

    rec = DeviceRecord(limit=10)
    times = [0.0, 5.0] + [5.0 + 0.01 * i for i in range(1, 24)]  # one 5 s gap, early, then 10 ms apart
    for i, t in enumerate(times):
        rec.receive(ReceivedFrame(t, bytes([i]), valid=i != 3, error="" if i != 3 else "crc"))
        rec.send(SentFrame(t, b"x"))
    assert len(rec.frames) == 10 and rec.frames[0].raw == bytes([15]) and rec.frames[-1].raw == bytes([24])
    assert rec.dropped == {"frames": 15, "sent": 15, "current_changes": 0} and rec.received_count == 25
    assert rec.max_gap_s == pytest.approx(5.0)  # the gap's frames are long forgotten; the figure is not
    assert rec.last_valid_s == times[-1]
    for i in range(25):  # current changes at t = i s to i mA: the older half forgotten at once when full
        rec.set_delivered(float(i), (float(i),))
    dropped = rec.dropped["current_changes"]
    assert dropped > 0 and len(rec.trace_t) <= 10
    oldest = rec.trace_t[0]
    assert rec.delivered(24.5, 1) == (24.0,)
    assert rec.delivered(oldest - 0.5, 1) == (oldest - 1.0,)  # until the oldest change kept: the one before
    assert math.isnan(rec.delivered(oldest - 1.5, 1)[0])  # before a forgotten change: not known, not guessed
    rec.clear()
    assert not rec.frames and rec.max_gap_s == 0.0 and rec.received_count == 0
    assert rec.dropped["current_changes"] == dropped and rec.delivered(oldest - 0.5, 1) == (oldest - 1.0,)
    with pytest.raises(ValueError, match="limit"):
        DeviceRecord(limit=1)
