"""ScienceMode2 framing and the RehaStim 2 driver, against values and a small fake device written here from
the public protocol description (v1.24), not from the code under test."""

from __future__ import annotations

import os
import select
import threading
import time
import tty

import pytest
from hypothesis import given, settings, strategies as st

from fesmpc.devices.base import DeviceFaultError, StimulationSettings, StimulatorProtocol
from fesmpc.devices.sciencemode2 import (
    Command,
    FrameDecoder,
    Packet,
    RehaStim2,
    ScienceMode2Error,
    crc8,
    decode_frame,
    encode_frame,
    encode_init_channel_list_mode,
    encode_start_channel_list_mode,
    main_interval_code,
    stuff,
    unstuff,
)
from fesmpc.errors import InputError


# -- an independent reference of the framing (section 2.2) ----------------------------------------------------
def ref_crc8(data: bytes) -> int:
    crc = 0
    for byte in data:
        for bit in range(7, -1, -1):  # MSB first, polynomial x^8 + x^2 + x + 1
            top = ((crc >> 7) ^ (byte >> bit)) & 1
            crc = ((crc << 1) & 0xFF) ^ (0x07 if top else 0)
    return crc


def ref_stuff(data: bytes) -> bytes:
    return b"".join(bytes([0x81, b ^ 0x55]) if b in (0xF0, 0x0F, 0x81) else bytes([b]) for b in data)


def ref_unstuff(data: bytes) -> bytes:
    out, i = bytearray(), 0
    while i < len(data):
        if data[i] == 0x81:
            out.append(data[i + 1] ^ 0x55)
            i += 2
        else:
            out.append(data[i])
            i += 1
    return bytes(out)


def ref_frame(number: int, command: int, data: bytes = b"") -> bytes:
    payload = ref_stuff(bytes([number, command]) + data)
    return bytes([0xF0, 0x81, ref_crc8(payload) ^ 0x55, 0x81, len(payload) ^ 0x55]) + payload + b"\x0f"


# -- known answers ------------------------------------------------------------------------------------------
def test_crc8_check_value_and_reference():
    assert crc8(b"123456789") == 0xF4  # CRC-8 (poly 0x07, init 0): the catalogue's check value
    assert crc8(b"") == 0
    for data in (b"\x00", b"\xff", b"\x81\x5a\x04", bytes(range(256))):
        assert crc8(data) == ref_crc8(data)


def test_packet_number_0x0f_is_stuffed():
    frame = encode_frame(0x0F, Command.Watchdog)
    # payload 0F 04 -> stuffed 81 5A 04 (3 bytes, LEN^55 = 0x56); CRC over the stuffed bytes
    assert frame == bytes([0xF0, 0x81, ref_crc8(b"\x81\x5a\x04") ^ 0x55, 0x81, 0x56, 0x81, 0x5A, 0x04, 0x0F])
    assert frame == bytes.fromhex("f0 81 a7 81 56 81 5a 04 0f")  # CRC 0xF2, worked by hand
    assert decode_frame(frame) == Packet(0x0F, 4, b"")


def test_stuffing_examples_from_the_document():
    assert stuff(b"\xf0") == b"\x81\xa5"  # section 2.2's example
    assert stuff(b"\x0f\x81\x55\x00") == b"\x81\x5a\x81\xd4\x55\x00"
    assert unstuff(b"\x81\xa5\x81\x5a\x81\xd4") == b"\xf0\x0f\x81"
    for bad in (b"\x81", b"\x81\x00", b"\xf0", b"\x0f", b"\x81\x81"):
        with pytest.raises(ScienceMode2Error):
            unstuff(bad)


def _number_with_crc(command: int, data: bytes, crc: int) -> int:
    return next(n for n in range(256) if ref_crc8(ref_stuff(bytes([n, command]) + data)) == crc)


@pytest.mark.parametrize("crc, second", [(0x5A, 0x0F), (0xA5, 0xF0)])
def test_ack_whose_escaped_crc_is_a_start_or_stop_byte(crc, second):
    n = _number_with_crc(Command.InitChannelListModeAck, b"\x00", crc)
    frame = ref_frame(n, Command.InitChannelListModeAck, b"\x00")
    assert frame[:3] == bytes([0xF0, 0x81, second])
    assert encode_frame(n, Command.InitChannelListModeAck, b"\x00") == frame
    assert decode_frame(frame) == Packet(n, 31, b"\x00")
    dec = FrameDecoder()
    assert dec.feed(b"\x0f\x00" + frame + frame) == [Packet(n, 31, b"\x00")] * 2
    got = [p for b in frame for p in dec.feed(bytes([b]))]
    assert got == [Packet(n, 31, b"\x00")]


def test_length_byte_0x0f():
    data = b"\xf0" * 28 + b"\x00" * 32  # 2 + 56 + 32 = 90 stuffed bytes: LEN^55 = 0x0F
    frame = encode_frame(1, Command.StartChannelListMode, data)
    assert frame[3:5] == b"\x81\x0f" and frame == ref_frame(1, 32, data)
    assert FrameDecoder().feed(frame) == [Packet(1, 32, data)]


def test_payload_encodings():
    # InitChannelListMode: lf factor 0, channels 1+2, lf channels 0, IPI code 13 (8 ms), main code 59 (30.5 ms)
    assert encode_init_channel_list_mode((1, 2), 1000 / 33) == bytes([0, 3, 0, 13, 0, 59, 0])
    assert encode_init_channel_list_mode((8,), 1025) == bytes([0, 0x80, 0, 13, 0x08, 0x00, 0])
    # StartChannelListMode: per channel mode 0, pulse width MSB, LSB, current
    assert encode_start_channel_list_mode(300, (0, 126)) == bytes([0, 1, 44, 0, 0, 1, 44, 126])
    assert main_interval_code(8) == 14 and main_interval_code(20) == 38
    for bad in (7.7, 1025.3, float("nan")):
        with pytest.raises(InputError, match=r"\[8, 1025\] ms"):
            main_interval_code(bad)
    with pytest.raises(InputError, match=r"pulse_width_us .*\[20, 500\]"):
        encode_start_channel_list_mode(501, (0,))
    with pytest.raises(InputError, match=r"currents_mA\[0\] must be a multiple of 2 mA in \[0, 126\]"):
        encode_start_channel_list_mode(300, (3,))
    with pytest.raises(InputError, match=r"channels must be channel numbers in \[1, 8\]"):
        encode_init_channel_list_mode((0,), 20)
    with pytest.raises(InputError, match=r"packet_number must be an integer in \[0, 255\]"):
        encode_frame(256, 4)


# -- the stream decoder -------------------------------------------------------------------------------------
FRAMES = [
    ref_frame(0x0F, 33, b"\x00"),
    ref_frame(7, 38, b"\xfe"),
    ref_frame(0x81, 1, b"\x01"),
    ref_frame(0xF0, 11, b"\x00\x02"),
]
PACKETS = [Packet(0x0F, 33, b"\x00"), Packet(7, 38, b"\xfe"), Packet(0x81, 1, b"\x01"), Packet(0xF0, 11, b"\x00\x02")]


def test_decoder_byte_by_byte_and_in_one_chunk():
    dec = FrameDecoder()
    assert [p for b in b"".join(FRAMES) for p in dec.feed(bytes([b]))] == PACKETS
    assert FrameDecoder().feed(b"".join(FRAMES)) == PACKETS
    assert dec.errors == 0


def test_decoder_drops_garbage_and_broken_frames():
    dec = FrameDecoder()
    stream = (
        b"\x00\x0f\x81"
        + FRAMES[0]
        + b"\xf0\xf0\x81"
        + FRAMES[1]
        + FRAMES[2][:6]
        + FRAMES[3]
        + FRAMES[1][:-1]
        + b"\x00"
        + FRAMES[2]
    )
    assert dec.feed(stream) == [PACKETS[0], PACKETS[1], PACKETS[3], PACKETS[2]]
    assert dec.errors >= 4
    bad_crc = bytearray(FRAMES[0])
    bad_crc[2] ^= 1
    assert dec.feed(bytes(bad_crc)) == [] and "checksum" in dec.last_error
    assert dec.feed(FRAMES[0][:-2]) == []  # truncated: kept until it can be judged
    assert dec.feed(FRAMES[1]) == [PACKETS[1]]  # ... the start byte of the next frame breaks it


def test_decode_frame_is_strict():
    for bad in (b"", b"\xf0", FRAMES[0][:-1], FRAMES[0] + b"\x00", b"\x00" + FRAMES[0], FRAMES[0] + FRAMES[1]):
        with pytest.raises(ScienceMode2Error):
            decode_frame(bad)


def _appears_in_order(packets: list[Packet], stream: bytes) -> bool:
    at = 0
    for p in packets:
        at = stream.find(encode_frame(p.number, p.command, p.data), at)
        if at < 0:
            return False
        at += 1
    return True


# pieces that make the fuzzer meet the hard cases often: frames, their halves, escapes, start/stop bytes
FRAGMENTS = [f for fr in FRAMES for f in (fr, fr[:4], fr[4:], fr[:-1])] + [
    bytes([b]) for b in (0xF0, 0x0F, 0x81, 0xA5, 0x5A, 0xD4)
]
FUZZ = settings(max_examples=3000, deadline=None, database=None)


def _expand(program: bytes) -> bytes:
    """Bytes below 0xC0 stand for themselves, the others for a fragment (cheap to generate, still shrinkable)."""
    return b"".join(bytes([b]) if b < 0xC0 else FRAGMENTS[b % len(FRAGMENTS)] for b in program)


def _split(stream: bytes, size: int) -> list[bytes]:
    return [stream[k : k + size] for k in range(0, len(stream), size)] or [b""]


@FUZZ
@given(st.binary(max_size=60), st.integers(1, 24))
def test_fuzz_arbitrary_bytes(program, size):
    raw = _expand(program)
    dec = FrameDecoder()
    out = [p for c in _split(raw, size) for p in dec.feed(c)]  # never raises
    assert _appears_in_order(out, raw)  # and every packet re-encodes to bytes it came from
    for start in (0, raw.find(0xF0)):
        try:
            packet = decode_frame(raw[max(start, 0) :])
        except ScienceMode2Error:
            pass
        else:
            assert encode_frame(packet.number, packet.command, packet.data) == raw[max(start, 0) :]
    try:
        assert stuff(unstuff(raw)) == raw
    except ScienceMode2Error:
        pass


@FUZZ
@given(
    st.integers(0, 255),
    st.integers(0, 255),
    st.binary(max_size=60),
    st.integers(0, 1 << 16),
    st.integers(1, 255),
    st.integers(1, 40),
)
def test_fuzz_valid_frames_split_and_one_byte_changed(number, command, data, where, flip, size):
    frame = ref_frame(number, command, data)
    originals = [Packet(number, command, data), PACKETS[1], Packet(number, command, data)]
    stream, dec = frame + FRAMES[1] + frame, FrameDecoder()
    assert [p for c in _split(stream, size) for p in dec.feed(c)] == originals and dec.errors == 0
    bad = bytearray(frame)
    bad[where % len(bad)] ^= flip  # any other value at any one position
    with pytest.raises(ScienceMode2Error):
        decode_frame(bytes(bad))
    got = FrameDecoder().feed(bytes(bad) + FRAMES[1] + frame)
    assert all(p in originals for p in got) and got[-2:] == originals[1:]


@settings(max_examples=500, deadline=None, database=None)
@given(st.binary(max_size=100))
def test_fuzz_stuffing_round_trip(data):
    assert unstuff(stuff(data)) == data == ref_unstuff(ref_stuff(data))
    assert stuff(data) == ref_stuff(data)


# -- a fake RehaStim 2 on a pseudo-terminal -----------------------------------------------------------------
class FakeRehaStim2:
    """Speaks sections 3–5 of the document: Init every 0.5 s until InitAck, modes, acknowledgements."""

    def __init__(self, *, send_init: bool = True, connected: bool = False, mode: int = 0) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self.send_init, self.connected, self.mode = send_init, connected, mode
        self.results: dict[int, int] = {}  # command -> forced (error) result
        self.mute: set[int] = set()  # commands not acknowledged
        self.received: list[Packet] = []
        self.bad_frames = 0
        self.inits_sent: list[int] = []
        self._counter = 100
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def inject(self, raw: bytes) -> None:
        os.write(self.master, raw)

    def own(self, command: int, data: bytes) -> None:
        self._counter = (self._counter + 1) % 256
        self.inject(ref_frame(self._counter, command, data))

    def _run(self) -> None:
        buf, next_init = bytearray(), 0.0
        while not self._stop.is_set():
            if self.send_init and not self.connected and time.monotonic() >= next_init:
                self.own(1, b"\x01")
                self.inits_sent.append(self._counter)
                next_init = time.monotonic() + 0.5
            try:
                if select.select([self.master], [], [], 0.005)[0]:
                    buf += os.read(self.master, 4096)
            except (OSError, ValueError):  # the test closed the port (its descriptor is -1 then)
                return
            while (i := buf.find(0xF0)) >= 0 and len(buf) >= i + 6 and len(buf) >= i + 6 + (buf[i + 4] ^ 0x55):
                n = buf[i + 4] ^ 0x55
                crc, payload, end = buf[i + 2] ^ 0x55, bytes(buf[i + 5 : i + 5 + n]), buf[i + 5 + n]
                del buf[: i + 6 + n]
                raw = ref_unstuff(payload)
                if end != 0x0F or ref_crc8(payload) != crc or ref_stuff(raw) != payload:
                    self.bad_frames += 1
                    continue
                self._answer(Packet(raw[0], raw[1], raw[2:]))

    def _answer(self, p: Packet) -> None:
        self.received.append(p)
        if p.command == 2:
            self.connected, self.mode = True, 0
            return
        if not self.connected or p.command == 4 or p.command in self.mute:
            return
        result = {10: 0, 30: -3 if self.mode != 0 else 0, 32: -3 if self.mode == 0 else 0, 34: 0}.get(p.command)
        if result is None:
            self.inject(ref_frame(p.number, 3, bytes([p.command])))
            return
        if p.command == 30 and len(p.data) != 7:
            result = -2
        if p.command == 32 and (
            len(p.data) != 4 * bin(self.channels).count("1") or any(p.data[k] > 130 for k in range(3, len(p.data), 4))
        ):
            result = -2
        result = self.results.get(p.command, result)
        data = bytes([result & 0xFF]) + (bytes([self.mode]) if p.command == 10 and result == 0 else b"")
        if result == 0:
            if p.command == 30:
                self.mode, self.channels = 1, p.data[1]
            elif p.command == 32:
                self.mode = 2
            elif p.command == 34:
                self.mode = 0
        self.inject(ref_frame(p.number, p.command + 1, data))

    channels = 0

    def commands(self) -> list[int]:
        return [p.command for p in self.received]


SETTINGS = StimulationSettings(channels=(1, 2), pulse_width_us=300.0, frequency_hz=33.0, current_limit_mA=60.0)


@pytest.fixture
def fake():
    dev = FakeRehaStim2()
    yield dev
    dev.close()


@pytest.fixture
def stim(fake):
    st2 = RehaStim2(fake.path)
    yield st2
    st2.close()


def _until(fn, timeout_s: float = 1.0):
    """Call ``fn`` until it raises (returns the exception) or the timeout passes (fails)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            fn()
        except DeviceFaultError as exc:
            return exc
        time.sleep(0.005)
    pytest.fail(f"{fn} raised nothing within {timeout_s} s")


def test_is_a_stimulator_protocol(stim):
    assert isinstance(stim, StimulatorProtocol)
    assert (stim.name, stim.current_step_mA, stim.watchdog_s) == ("RehaStim 2", 2.0, 1.2)


def test_handshake_configures_and_starts_at_zero(fake, stim):
    period = stim.initialise(SETTINGS)
    assert period == pytest.approx(0.0305) and stim.period_s == period  # 1/33 Hz -> 30.5 ms (0.5 ms steps)
    assert fake.commands() == [2, 30, 32] and fake.bad_frames == 0
    init_ack, init, start = fake.received
    assert init_ack.number in fake.inits_sent and init_ack.data == b"\x00"  # echoes the device's number
    assert init.data == bytes([0, 0b11, 0, 13, 0, 59, 0])
    assert start.data == bytes([0, 1, 44, 0, 0, 1, 44, 0])
    assert fake.mode == 2
    assert set(stim.last_sent_times) == {Command.InitAck, Command.InitChannelListMode, Command.StartChannelListMode}


def test_update_keep_alive_stop_and_initialise_again(fake, stim):
    stim.initialise(SETTINGS)
    stim.update((20.0, 60.0))
    assert fake.received[-1] == Packet(fake.received[-1].number, 32, bytes([0, 1, 44, 20, 0, 1, 44, 60]))
    stim.keep_alive()
    stim.poll()
    stim.stop()
    assert fake.mode == 0 and fake.commands()[-2:] == [10, 34]  # keep-alive: GetStimulationMode (answered)
    with pytest.raises(ScienceMode2Error, match="before initialise"):
        stim.update((0.0, 0.0))
    t0 = time.monotonic()
    stim.initialise(SETTINGS)  # the device is in start mode after a stop: InitChannelListMode accepted again
    assert time.monotonic() - t0 < 0.5 and fake.mode == 2
    assert fake.commands()[-3:] == [10, 30, 32]  # already connected: asks the mode, no new handshake
    assert fake.bad_frames == 0


def test_packet_numbers_wrap_and_are_stuffed(fake, stim):
    stim.initialise(SETTINGS)
    for k in range(260):
        stim.update((2.0 * (k % 30), 0.0))
    numbers = [p.number for p in fake.received]
    assert 0x0F in numbers and 0xF0 in numbers and 0x81 in numbers and fake.bad_frames == 0
    assert numbers[-1] == (numbers[1] + 261) % 256 and stim.stale_acks == 0


def test_update_refuses_what_the_device_must_not_get(fake, stim):
    stim.initialise(SETTINGS)
    sent = len(fake.received)
    for bad, field in (
        ((3.0, 0.0), "channel 1"),
        ((0.0, 62.0), r"channel 2.*\[0, 60\]"),
        ((128.0, 0.0), "channel 1"),
        ((float("nan"), 0.0), "channel 1"),
        ((-2.0, 0.0), "channel 1"),
    ):
        with pytest.raises(InputError, match=rf"currents_mA \({field}"):
            stim.update(bad)
    with pytest.raises(InputError, match="2 entries"):
        stim.update((0.0,))
    time.sleep(0.05)
    assert len(fake.received) == sent


def test_error_acknowledgement(fake, stim):
    fake.results[30] = -2
    with pytest.raises(DeviceFaultError) as err:
        stim.initialise(SETTINGS)
    assert err.value.fault.kind == "error_ack"
    assert str(err.value) == "RehaStim 2 refused InitChannelListMode: parameter error"


def test_wrong_mode_and_unknown_command_acknowledgements(fake, stim):
    stim.initialise(SETTINGS)
    fake.results[32] = -3
    with pytest.raises(DeviceFaultError, match="refused StartChannelListMode: wrong mode") as err:
        stim.update((2.0, 2.0))
    assert err.value.fault.kind == "error_ack"


def test_silent_device_gives_up_in_time():
    dev = FakeRehaStim2(send_init=False)
    stim = RehaStim2(dev.path)
    try:
        t0 = time.monotonic()
        with pytest.raises(DeviceFaultError) as err:
            stim.initialise(SETTINGS)
        elapsed = time.monotonic() - t0
        assert 1.4 <= elapsed <= 1.8
        assert err.value.fault.kind == "no_ack"
        assert "sent nothing within 1.5 s (unplugged or switched off?)" in str(err.value)
        assert dev.path in str(err.value)
        assert [p.command for p in dev.received] == [10]  # probed once after about 1 s
    finally:
        stim.close()
        dev.close()


def test_device_already_connected_answers_the_probe():
    dev = FakeRehaStim2(send_init=False, connected=True, mode=2)  # e.g. left stimulating by a crashed program
    dev.channels = 0b11
    stim = RehaStim2(dev.path)
    try:
        assert stim.initialise(SETTINGS) == pytest.approx(0.0305)
        assert [p.command for p in dev.received] == [10, 34, 30, 32]  # mode 2: stopped before InitChannelListMode
    finally:
        stim.close()
        dev.close()


def test_missing_acknowledgement(fake, stim):
    stim.initialise(SETTINGS)
    fake.mute.add(32)
    t0 = time.monotonic()
    with pytest.raises(DeviceFaultError, match="did not acknowledge StartChannelListMode within 100 ms") as err:
        stim.update((2.0, 2.0))
    assert err.value.fault.kind == "no_ack" and 0.09 <= time.monotonic() - t0 <= 0.3
    fake.mute.add(34)
    with pytest.raises(DeviceFaultError, match="StopChannelListMode") as err:
        stim.stop()
    assert err.value.fault.kind == "no_ack"


def test_stale_acknowledgement_is_ignored_and_counted(fake, stim):
    stim.initialise(SETTINGS)
    last = fake.received[-1].number
    fake.inject(ref_frame(last, 33, b"\xfe"))  # an old number (even an error) is not this command's answer
    time.sleep(0.02)
    stim.update((4.0, 4.0))
    assert stim.stale_acks == 1


@pytest.mark.parametrize(
    "code, kind, text",
    [
        (-1, "emergency_switch", "emergency switch pressed or not connected"),
        (-2, "electrode", "electrode error"),
        (-3, "module", "stimulation module error"),
    ],
)
def test_stimulation_error(fake, code, kind, text):
    stim = RehaStim2(fake.path)
    try:
        stim.initialise(StimulationSettings((1,), 250.0, 50.0, 40.0))
        fake.own(38, bytes([code & 0xFF]))
        err = _until(stim.poll)
        assert err.fault.kind == kind and err.fault.channel == 1
        assert str(err) == f"RehaStim 2: {text} on channel 1"
        with pytest.raises(ScienceMode2Error):  # the device stopped: no update until initialised again
            stim.update((0.0,))
    finally:
        stim.close()


def test_stimulation_error_while_waiting_for_an_ack_names_all_channels(fake, stim):
    stim.initialise(SETTINGS)
    fake.mute.add(32)
    fake.own(38, b"\xfe")
    with pytest.raises(DeviceFaultError, match="electrode error on channels 1, 2") as err:
        stim.update((2.0, 2.0))
    assert err.value.fault.kind == "electrode" and err.value.fault.channel is None


def test_device_reset_is_a_fault(fake, stim):
    stim.initialise(SETTINGS)
    fake.connected, fake.mode = False, 0  # its watchdog fired: Init again every 500 ms
    err = _until(stim.keep_alive)
    # the keep-alive's GetStimulationMode goes unanswered by a reset device (it ignores commands until its Init
    # is answered): a no_ack fault, or the reset itself if its next Init arrived first
    assert (err.fault.kind, str(err)) in {
        ("module", "RehaStim 2 reset itself (watchdog or power)"),
        ("no_ack", "RehaStim 2 on " + stim.port_name + " did not acknowledge GetStimulationMode within 100 ms"),
    }
    assert stim.initialise(SETTINGS) == pytest.approx(0.0305)  # a new handshake answers the next Init


def test_port_errors_and_close(fake, stim):
    stim.initialise(SETTINGS)
    os.close(fake.master)  # the cable is pulled
    fake.master = -1
    err = _until(stim.poll)
    assert err.fault.kind == "port"
    stim.close()
    stim.close()
    with pytest.raises(DeviceFaultError, match="port is closed") as e2:
        stim.keep_alive()
    assert e2.value.fault.kind == "port"
    missing = RehaStim2("/dev/does-not-exist-sm2")  # opens nothing yet
    with pytest.raises(DeviceFaultError, match="cannot open /dev/does-not-exist-sm2") as e3:
        missing.initialise(SETTINGS)
    assert e3.value.fault.kind == "port"
    missing.close()


def test_constructor_checks_its_timeout(fake):
    for bad in (0, -1, 2.0, float("nan")):
        with pytest.raises(InputError, match=r"ack_timeout_s must be in \(0, 1\] s"):
            RehaStim2(fake.path, ack_timeout_s=bad)


# -- a cross-check against the project's independently written emulator -----------------------------------
def test_against_the_rehastim2_emulator():
    from fesmpc.devices.emulators.rehastim2 import RehaStim2Emulator

    with RehaStim2Emulator(first_init_s=0.05) as emu:
        stim = RehaStim2(emu.port)
        try:
            assert stim.initialise(SETTINGS) == pytest.approx(0.0305)
            assert emu.connected and emu.mode == "started" and emu.active_channels == (1, 2)
            assert emu.main_interval_s == pytest.approx(0.0305)
            stim.update((10.0, 24.0))
            time.sleep(0.08)  # the current changes at the next pulse (every 30.5 ms)
            assert emu.current_mA[:2] == (10.0, 24.0)
            stim.keep_alive()
            stim.stop()
            assert emu.stop_acked and emu.mode == "start" and not emu.stimulating
            stim.initialise(SETTINGS)  # again after a stop
            emu.inject("electrode", channel=2)
            err = _until(stim.keep_alive)
            assert err.fault.kind == "electrode" and "channels 1, 2" in str(err)
            stim.initialise(SETTINGS)
            emu.inject("error_ack", code=-2)
            with pytest.raises(DeviceFaultError, match="refused StartChannelListMode: parameter error"):
                stim.update((2.0, 2.0))
            emu.inject("silent")
            with pytest.raises(DeviceFaultError, match="did not acknowledge StopChannelListMode") as err2:
                stim.stop()
            assert err2.value.fault.kind == "no_ack"
            assert emu.bad_crc == emu.bad_length == emu.bad_escape == 0
        finally:
            stim.close()
