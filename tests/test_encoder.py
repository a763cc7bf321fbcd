"""The encoder line protocol (known answers, fuzzing) and SerialEncoder against EncoderEmulator on a real pty."""

import math
import os
import shutil
import subprocess
import threading
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from fesmpc.devices.base import DeviceError, Sensor
from fesmpc.devices.emulators.encoder import FAULT_KINDS, EncoderEmulator
from fesmpc.devices.encoder import SerialEncoder
from fesmpc.devices.encoder_lines import (
    FLAG_QUAD_ERROR,
    FLAG_TX_DROPPED,
    FLAG_ZERO_ACK,
    FLAG_ZEROED,
    EncoderLine,
    EncoderProtocolError,
    count_to_angle_rad,
    crc8,
    format_line,
    parse_line,
)
from fesmpc.plant import Reading
from fesmpc.runtime.safety import Supervisor


def smbus_bitwise(data: bytes) -> int:
    """CRC-8/SMBUS written out bit by bit (independent of the module's table)."""
    crc = 0
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) if crc & 0x80 else crc << 1
            crc &= 0xFF
    return crc


def crc8_bitwise(data: bytes) -> int:
    """The line checksum by its definition: SMBUS over the characters given odd parity in bit 7."""
    return smbus_bitwise(bytes(c | 0x80 if bin(c).count("1") % 2 == 0 else c for c in data))


def line_by_hand(payload: str) -> bytes:
    return f"${payload}*{crc8_bitwise(payload.encode()):02X}\r\n".encode()


# ------------------------------------------------------------------------------------------ known answers
def test_crc8_check_value():
    assert smbus_bitwise(b"123456789") == 0xF4  # the catalogue's check value of CRC-8/SMBUS: the reference is right
    assert smbus_bitwise(b"12\xb34\xb5\xb678\xb9") == crc8(b"123456789") == crc8_bitwise(b"123456789")


@pytest.mark.parametrize(
    "payload, fields",
    [
        ("ENC,0,0,0,0", EncoderLine(0, 0, 0, 0)),
        ("ENC,1,2000,-3,65", EncoderLine(1, 2000, -3, 65)),
        (
            "ENC,4294967295,4294967295,-2147483648,127,2147483647",
            EncoderLine(2**32 - 1, 2**32 - 1, -(2**31), 127, 2**31 - 1),
        ),
        ("ENC,17,34000,2147483647,1,-5", EncoderLine(17, 34000, 2**31 - 1, 1, -5)),
    ],
)
def test_known_lines(payload, fields):
    line = line_by_hand(payload)
    assert parse_line(line) == fields
    assert format_line(fields.seq, fields.t_us, fields.count, fields.flags, fields.torque_raw) == line


def test_a_literal_line():
    assert format_line(1, 2, -3, 65, 17) == b"$ENC,1,2,-3,65,17*27\r\n"
    assert crc8_bitwise(b"ENC,1,2,-3,65,17") == 0x27


@pytest.mark.parametrize(
    "line, why",
    [
        (line_by_hand("ENC,1,2,3,0")[:-2] + b"\n", "end"),  # no \r
        (line_by_hand("ENC,1,2,3,0").replace(b"*", b"#"), "end"),
        (b"$ENC,1,2,3,0*" + b"%02x" % crc8_bitwise(b"ENC,1,2,3,0") + b"\r\n", "upper-case"),  # 'a'..'f' refused
        (line_by_hand("ENC,1,2,3"), "fields"),
        (line_by_hand("ENC,1,2,3,0,4,5"), "fields"),
        (line_by_hand("ENC,01,2,3,0"), "canonical"),
        (line_by_hand("ENC,1,2,+3,0"), "canonical"),
        (line_by_hand("ENC,1,2,-0,0"), "canonical"),
        (line_by_hand("ENC,1,2, 3,0"), "canonical"),
        (line_by_hand("ENC,1,2,3_0,0"), "canonical"),
        (line_by_hand("ENC,4294967296,2,3,0"), "outside"),
        (line_by_hand("ENC,1,2,2147483648,0"), "outside"),
        (line_by_hand("ENC,1,2,3,128"), "reserved"),
        (line_by_hand("ENC,1,2,3,256"), "outside"),
        (line_by_hand("ENX,1,2,3,0"), "start"),
        (line_by_hand("ENC,1,2,3,0").replace(b"*", b"*0"), "end"),
        ("$ENC,1,2,3,0*00\r\n", "bytes"),
        (b"$ENC,1,2,\xb3,0*00\r\n", "ASCII"),
        (b"$ENC," + b"1" * 70 + b"*00\r\n", "longer"),
        (b"", "start"),
        (b"\r\n", "start"),
    ],
)
def test_malformed_lines_are_refused(line, why):
    with pytest.raises(EncoderProtocolError, match=why):
        parse_line(line)


def test_bad_checksum_is_refused():
    good = line_by_hand("ENC,5,6,7,0")
    bad = good[:-4] + b"%02X\r\n" % (int(good[-4:-2], 16) ^ 1)
    with pytest.raises(EncoderProtocolError, match="checksum"):
        parse_line(bad)


def test_format_refuses_out_of_range():
    with pytest.raises(EncoderProtocolError):
        format_line(-1, 0, 0)
    with pytest.raises(EncoderProtocolError):
        format_line(0, 0, 2**31)
    with pytest.raises(EncoderProtocolError):
        format_line(0, 0, 0, 0x80)
    with pytest.raises(EncoderProtocolError):
        format_line(0, 0, True)


# ------------------------------------------------------------------------------------------ fuzzing
U32 = st.integers(0, 2**32 - 1)
I32 = st.integers(-(2**31), 2**31 - 1)
valid_lines = st.builds(format_line, U32, U32, I32, st.integers(0, 0x7F), st.none() | I32)


def check_only_exact(data: bytes) -> None:
    """parse_line raises only EncoderProtocolError, and parses only what format_line writes exactly."""
    try:
        fields = parse_line(data)
    except EncoderProtocolError:
        return
    assert format_line(fields.seq, fields.t_us, fields.count, fields.flags, fields.torque_raw) == data


@settings(max_examples=3000, deadline=None)
@given(st.binary(max_size=80))
def test_fuzz_random_bytes(data):
    check_only_exact(data)


@settings(max_examples=3000, deadline=None)
@given(st.binary(max_size=40), st.sampled_from([b"$ENC,", b"$ENC,1,2,3,0*", b"$"]), st.binary(max_size=8))
def test_fuzz_random_bytes_with_a_prefix(tail, prefix, end):
    check_only_exact(prefix + tail + end + b"\r\n")


@settings(max_examples=3000, deadline=None)
@given(valid_lines, st.data())
def test_fuzz_one_character_changed_is_always_caught(line, data):
    i = data.draw(st.integers(0, len(line) - 1))
    how = data.draw(st.sampled_from(["substitute", "insert", "delete"]))
    if how == "substitute":
        c = data.draw(st.integers(0, 255).filter(lambda b: b != line[i]))
        mutated = line[:i] + bytes([c]) + line[i + 1 :]
    elif how == "insert":
        mutated = line[:i] + bytes([data.draw(st.integers(0, 255))]) + line[i:]
    else:
        mutated = line[:i] + line[i + 1 :]
    with pytest.raises(EncoderProtocolError):
        parse_line(mutated)


@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(valid_lines, st.lists(st.tuples(st.integers(0, 63), st.integers(0, 255)), min_size=2, max_size=6))
def test_fuzz_several_changes_fail_or_are_another_exact_line(line, changes):
    mutated = bytearray(line)
    for i, c in changes:
        mutated[i % len(mutated)] = c
    check_only_exact(bytes(mutated))


# ------------------------------------------------------------------------------------------ on a pty
CPR = 4000  # counts per revolution: 0.09 deg per count


def wait_for(predicate, timeout_s=1.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.002)
    return False


class Angle:
    def __init__(self, deg):
        self.rad = math.radians(deg)

    def __call__(self):
        return self.rad


@pytest.fixture
def rig():
    """An emulator at 30 deg and a started SerialEncoder on its pty."""
    angle = Angle(30.0)
    emu = EncoderEmulator(angle, counts_per_rev=CPR).start()
    enc = SerialEncoder(emu.port, counts_per_rev=CPR)
    enc.start()
    assert wait_for(lambda: enc.lines >= 3)
    yield emu, enc, angle
    enc.close()
    emu.stop()


def kinds(events):
    return [e["kind"] for e in events]


def test_serial_encoder_is_a_sensor():
    assert isinstance(SerialEncoder("loop://", counts_per_rev=CPR), Sensor)


@pytest.mark.parametrize("offset_deg, invert", [(0.0, False), (10.0, False), (120.0, True)])
def test_angle_conversion(offset_deg, invert):
    angle = Angle(0.0)
    with (
        EncoderEmulator(angle, counts_per_rev=CPR, offset_deg=offset_deg, invert=invert) as emu,
        SerialEncoder(emu.port, counts_per_rev=CPR, offset_deg=offset_deg, invert=invert) as enc,
    ):
        for deg in (2.0, 30.0, 45.03, 89.99, 110.0):
            angle.rad = math.radians(deg)
            n = enc.lines
            assert wait_for(lambda n=n: enc.lines >= n + 3)  # lines sent after the change
            got = math.degrees(enc.read().value)
            assert abs(got - deg) <= 0.045 + 1e-9  # half a count of 0.09 deg
    res = 360.0 / CPR
    assert res == pytest.approx(0.09)
    assert math.degrees(count_to_angle_rad(333, CPR)) == pytest.approx(333 * 0.09)


def test_read_values_and_freshness(rig):
    emu, enc, angle = rig
    first = enc.read()
    assert first.fresh and first.seq >= 0 and first.flags == 0
    assert abs(math.degrees(first.value) - 30.0) <= 0.045
    assert first.t_device_s >= 0 and first.t_host_s <= time.monotonic()
    again = enc.read()
    assert not again.fresh and again.seq == first.seq and again.value == first.value
    assert wait_for(lambda: enc.read().fresh)
    angle.rad = math.radians(60.0)
    assert wait_for(lambda: abs(math.degrees(enc.read().value) - 60.0) <= 0.045)


def test_stale_after_the_stream_stops(rig):
    emu, enc, _ = rig
    emu.inject("stop")
    time.sleep(0.02)
    enc.read()  # whatever arrived before the stop
    time.sleep(enc.stale_after_s + 0.02)
    assert not enc.read().fresh
    assert not enc.read().fresh
    emu.resume()
    assert wait_for(lambda: enc.read().fresh)


def test_a_sample_older_than_stale_after_is_stale():
    angle = Angle(20.0)
    with (
        EncoderEmulator(angle, rate_hz=10) as emu,
        SerialEncoder(emu.port, counts_per_rev=CPR, stale_after_s=0.02) as enc,
    ):
        assert wait_for(lambda: enc.lines >= 1)
        n = enc.lines
        assert wait_for(lambda: enc.lines > n)
        time.sleep(0.03)  # new since the last read, but older than 20 ms
        assert not enc.read().fresh


def test_gap_is_an_event_and_not_interpolated(rig):
    emu, enc, _ = rig
    enc.drain_events()
    before = enc.read().seq
    emu.inject("gap", 5)
    assert wait_for(lambda: enc.gaps >= 1)
    events = enc.drain_events()
    assert "sensor_gap" in kinds(events)
    assert any("5 lost" in e["detail"] for e in events if e["kind"] == "sensor_gap")
    assert enc.lost_samples == 5
    assert enc.read().seq >= before + 6  # the numbers jump: nothing is made up for the lost samples


def test_garbled_lines_are_events_and_a_gap(rig):
    emu, enc, _ = rig
    enc.drain_events()
    emu.inject("garbled", 2)
    assert wait_for(lambda: enc.bad_lines >= 2 and enc.gaps >= 1)
    events = enc.drain_events()
    assert kinds(events).count("sensor_garbled") == 2
    assert any("checksum" in e["detail"] for e in events)
    assert any(e["kind"] == "sensor_gap" and "2 lost" in e["detail"] for e in events)
    emu.inject("garbled", 3, noise=True)
    assert wait_for(lambda: enc.bad_lines >= 3)
    assert "sensor_garbled" in kinds(enc.drain_events())
    assert wait_for(lambda: enc.read().fresh and math.isfinite(enc.read().value))


def test_jump_is_passed_through_for_the_supervisor(rig):
    emu, enc, _ = rig
    sup = Supervisor(dt=0.01)
    s = enc.read()
    assert sup.check_reading(Reading(0.0, s.value, math.nan, s.seq, s.fresh), 0, 0.0)
    emu.inject("jump", 400)  # 36 deg at once
    assert wait_for(lambda: abs(math.degrees(enc.read().value) - 66.0) <= 0.045)
    time.sleep(0.012)
    s = enc.read()
    assert s.fresh and abs(math.degrees(s.value) - 66.0) <= 0.045
    assert not sup.check_reading(Reading(0.01, s.value, math.nan, s.seq, s.fresh), 1, 0.01)
    assert sup.events[-1].kind == "sensor_implausible"


def test_freeze_repeats_the_sample_number(rig):
    emu, enc, _ = rig
    enc.drain_events()
    emu.inject("freeze", 10)
    assert wait_for(lambda: "sensor_repeat" in kinds(enc.drain_events()))
    time.sleep(0.004)
    a = enc.read()
    time.sleep(0.004)
    b = enc.read()
    assert b.seq == a.seq  # the supervisor sees a frozen sample number
    sup = Supervisor(dt=0.01)
    assert sup.check_reading(Reading(0.0, a.value, math.nan, a.seq, True), 0, 0.0)
    assert not sup.check_reading(Reading(0.01, b.value, math.nan, b.seq, True), 1, 0.01)
    assert sup.events[-1].kind == "sensor_frozen"


def test_reset_invalidates_the_angle_until_zeroed(rig):
    emu, enc, angle = rig
    emu.inject("reset")
    assert wait_for(lambda: "sensor_reset" in kinds(enc.drain_events()))
    assert math.isnan(enc.read().value)
    enc.zero(timeout_s=0.5)  # the knee is at offset_deg (0) now, says the operator
    s = enc.read()
    assert s.flags & FLAG_ZEROED and math.isfinite(s.value)
    assert wait_for(lambda: enc.read().value == 0.0)
    angle.rad = math.radians(40.0)  # moves 10 deg from where it was zeroed (30 deg)
    assert wait_for(lambda: abs(math.degrees(enc.read().value) - 10.0) <= 0.045)
    assert emu.zero_commands == 1


def test_quadrature_error_flag_gives_nan_until_zeroed(rig):
    emu, enc, _ = rig
    emu.inject("quad_error")
    assert wait_for(lambda: enc.read().flags & FLAG_QUAD_ERROR)
    assert math.isnan(enc.read().value)
    assert "sensor_flag" in kinds(enc.drain_events())
    enc.zero()
    assert wait_for(lambda: not enc.read().flags & FLAG_QUAD_ERROR)
    assert math.isfinite(enc.read().value)


def test_zero_times_out_without_an_answer(rig):
    emu, enc, _ = rig
    emu.inject("stop")
    with pytest.raises(DeviceError, match="acknowledge"):
        enc.zero(timeout_s=0.05)
    assert not FLAG_ZERO_ACK & enc.read().flags


def test_torque_field():
    torque = [12.5]
    with (
        EncoderEmulator(
            Angle(30.0), torque_source=lambda: torque[0], torque_Nm_per_count=0.01, torque_offset_counts=100
        ) as emu,
        SerialEncoder(emu.port, counts_per_rev=CPR, torque_Nm_per_count=0.01, torque_offset_counts=100) as enc,
    ):
        tq = enc.torque()
        assert isinstance(tq, Sensor) and tq.quantity == "torque"
        assert wait_for(lambda enc=enc: enc.lines >= 2)
        a, t = enc.read(), tq.read()
        assert a.fresh and t.fresh and t.seq == a.seq  # each view has its own freshness
        assert t.value == pytest.approx(12.5, abs=0.005)
        assert not tq.read().fresh
    with pytest.raises(DeviceError, match="torque"):
        SerialEncoder("loop://", counts_per_rev=CPR).torque()


def test_sequence_and_device_time_unwrap():
    with (
        EncoderEmulator(Angle(30.0), seq0=2**32 - 3, t0_us=2**32 - 1000) as emu,
        SerialEncoder(emu.port, counts_per_rev=CPR) as enc,
    ):
        seqs, times = [], []
        deadline = time.monotonic() + 1.0
        while len(seqs) < 8 and time.monotonic() < deadline:
            s = enc.read()
            if s.fresh:
                seqs.append(s.seq)
                times.append(s.t_device_s)
            time.sleep(0.002)
        assert seqs[-1] > 2**32  # counted on past the wrap
        assert all(b > a for a, b in zip(seqs, seqs[1:])) and all(b > a for a, b in zip(times, times[1:]))
        assert enc.gaps == 0 and "sensor_reset" not in kinds(enc.drain_events())


def test_no_port_is_a_device_error():
    with pytest.raises(DeviceError, match="/dev/does-not-exist"):
        SerialEncoder("/dev/does-not-exist", counts_per_rev=CPR).start()


def test_loop_url_opens_and_reads_nothing():
    with SerialEncoder("loop://", counts_per_rev=CPR) as enc:
        s = enc.read()
        assert not s.fresh and math.isnan(s.value) and s.seq == -1


def test_emulator_knows_its_faults():
    assert set(FAULT_KINDS) >= {"stop", "jump", "garbled", "gap", "freeze"}
    with pytest.raises(ValueError):
        EncoderEmulator(Angle(0.0)).inject("bogus")


def open_fds():
    return set(os.listdir("/proc/self/fd"))


def test_clean_shutdown_leaks_no_thread_or_fd():
    threads, fds = set(threading.enumerate()), open_fds()
    for _ in range(3):
        emu = EncoderEmulator(Angle(30.0)).start()
        enc = SerialEncoder(emu.port, counts_per_rev=CPR)
        enc.start()
        assert wait_for(lambda enc=enc: enc.lines >= 2)
        enc.close()
        enc.close()  # twice is fine
        emu.stop()
        emu.stop()
    assert set(threading.enumerate()) == threads
    assert open_fds() == fds


# ------------------------------------------------------------------------------------------ the firmware
FIRMWARE = Path(__file__).resolve().parents[1] / "docs" / "firmware"


@pytest.mark.skipif(shutil.which("g++") is None, reason="needs g++")
@pytest.mark.parametrize("torque", [0, 1])
def test_firmware_lines_on_the_host(tmp_path, torque):
    """The sketch's own decoding, timer path, zero command and line formatting, built with g++ against stub
    Arduino headers (docs/firmware/host_check): every line it writes parses, with the expected fields."""
    exe = tmp_path / "host_check"
    subprocess.run(
        [
            "g++",
            "-std=gnu++17",
            "-Wall",
            "-Werror",
            "-D__IMXRT1062__",
            f"-DWITH_TORQUE={torque}",
            "-I",
            str(FIRMWARE / "host_check"),
            str(FIRMWARE / "host_check" / "host_main.cpp"),
            "-o",
            str(exe),
        ],
        check=True,
        capture_output=True,
        timeout=120,
    )
    out = subprocess.run([str(exe)], check=True, capture_output=True, timeout=10).stdout
    lines = [parse_line(raw) for raw in out.splitlines(keepends=True)]
    assert [(x.seq, x.count) for x in lines[:6]] == [(k, 5 * (k + 1)) for k in range(6)]  # 5 edges a sample
    assert lines[6].flags == FLAG_QUAD_ERROR and lines[6].count == 30  # both channels at once: latched
    assert lines[7].count == 0 and lines[7].flags == FLAG_ZERO_ACK | FLAG_ZEROED  # "Z\n" clears the error
    assert lines[8].seq == 9 and lines[8].flags == FLAG_TX_DROPPED | FLAG_ZEROED  # sample 8 overwritten: a gap
    assert all((x.torque_raw is not None) == bool(torque) for x in lines)
