"""Fuzzing the UDP rig's decoder with Hypothesis: nothing but ProtocolError escapes, and nothing malformed is
ever taken as a message (the ScienceMode2 frames and the encoder lines are fuzzed beside their parsers)."""

from __future__ import annotations

import math

from hypothesis import HealthCheck, given, settings, strategies as st

from fesmpc.runtime.wire import (
    HEADER,
    MAGIC,
    SIZES,
    VERSION,
    ProtocolError,
    decode,
    encode,
    encode_command,
    encode_sensor,
)

FUZZ = settings(max_examples=3000, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])


def _valid_datagrams() -> st.SearchStrategy[bytes]:
    f = st.floats(allow_nan=True, allow_infinity=True, width=64)
    u32 = st.integers(0, 2**32 - 1)
    return st.one_of(
        st.builds(
            lambda seq, k, u, flags: encode_command(seq, k, u, flags, stamp_ns=1), u32, u32, f, st.integers(0, 255)
        ),
        st.builds(
            lambda seq, k, t, a, tq, c: encode_sensor(seq, k, t, a, tq, c, 0, stamp_ns=1), u32, u32, f, f, f, u32
        ),
    )


def _same(a: object, b: object) -> bool:
    """Field-wise equality that treats NaN as equal to NaN."""
    if type(a) is not type(b):
        return False
    for x, y in zip(vars(a).values(), vars(b).values()):
        if isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y):
            continue
        if x != y:
            return False
    return True


@FUZZ
@given(st.binary(max_size=200))
def test_arbitrary_bytes_raise_only_protocol_error(data):
    try:
        msg = decode(data)
    except ProtocolError:
        return
    # whatever decodes has the magic, the version and exactly its type's size, and re-encodes to its fields
    assert data[: len(MAGIC)] == MAGIC and len(data) in SIZES.values()
    assert _same(decode(encode(msg)), msg)


@FUZZ
@given(_valid_datagrams(), st.data())
def test_a_mutated_datagram_is_rejected_or_decodes_to_exactly_its_fields(datagram, data):
    i = data.draw(st.integers(0, len(datagram) - 1))
    b = data.draw(st.integers(0, 255))
    mutated = datagram[:i] + bytes([b]) + datagram[i + 1 :]
    try:
        msg = decode(mutated)
    except ProtocolError:
        assert i < HEADER.size  # only the header is checked: magic, version, type, size
        return
    # a change in the payload is a different, well-formed message: what it says is what is acted on,
    # field by field (the rig checks the values; see test_udp for its refusal of u outside [0, u_max])
    assert _same(decode(encode(msg)), msg)


@FUZZ
@given(_valid_datagrams(), st.integers(-8, 8))
def test_a_truncated_or_padded_datagram_is_rejected(datagram, delta):
    if delta == 0:
        return
    changed = datagram[:delta] if delta < 0 else datagram + bytes(delta)
    try:
        decode(changed)
    except ProtocolError as err:
        assert err.reason in ("short", "size")
    else:
        raise AssertionError("a datagram of the wrong size was decoded")


@FUZZ
@given(st.binary(min_size=0, max_size=64))
def test_wrong_magic_or_version_is_never_decoded(tail):
    good = encode_command(1, 1, 0.5, 0, stamp_ns=1)
    for bad in (b"XXXX" + good[4:], good[:4] + bytes([(VERSION + 1) % 256]) + good[5:]):
        try:
            decode(bad + tail)
        except ProtocolError as err:
            assert err.reason in ("magic", "version", "size")
        else:
            raise AssertionError("decoded a datagram with a wrong magic or version")


# ------------------------------------------------------------------------------- ScienceMode4 (P24) frames
from science_mode_4.protocol.packet import Packet as _Sm4Packet  # noqa: E402
from science_mode_4.protocol.protocol import Protocol as _Sm4Protocol  # noqa: E402

from fesmpc.devices.sciencemode4 import sm4_frame_is_valid  # noqa: E402


def _sm4(command: int, number: int, data: bytes) -> bytes:
    p = _Sm4Packet()  # a plain Packet: a subclass would register itself in the library's packet factory
    p._command, p.number = command, number
    p.get_data = lambda: data  # the library's framing of these bytes, to compare against
    return _Sm4Protocol.packet_to_bytes(p)


_SM4_FRAMES = st.builds(_sm4, st.integers(0, 1023), st.integers(0, 63), st.binary(max_size=40))


@FUZZ
@given(_SM4_FRAMES)
def test_sm4_frames_the_library_builds_are_valid(frame):
    assert sm4_frame_is_valid(frame)


@FUZZ
@given(_SM4_FRAMES, st.data())
def test_a_sm4_frame_with_any_byte_changed_is_never_taken(frame, data):
    i = data.draw(st.integers(0, len(frame) - 1))
    b = data.draw(st.integers(0, 255).filter(lambda v: v != frame[i]))
    assert not sm4_frame_is_valid(frame[:i] + bytes([b]) + frame[i + 1 :])


@FUZZ
@given(st.binary(max_size=120))
def test_arbitrary_bytes_are_never_a_sm4_frame_unless_exactly_one(data):
    if sm4_frame_is_valid(data):  # then it is exactly what the framing of its own content gives
        command, number, payload = _Sm4Protocol.extract_packet_data(data)
        assert _sm4(command, number, payload) == data
