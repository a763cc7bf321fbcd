"""The UDP rig: wire format, the rig-sim process, and the UdpRig client (real sockets on 127.0.0.1 only)."""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import select
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
import pytest

from fesmpc.model import load_participant
from fesmpc.plant import make_plant
from fesmpc.runtime.rig import Rig
from fesmpc.runtime.rigsim import RigSimServer, rig_sim_main
from fesmpc.runtime.udp import RigConnectionError, UdpRig
from fesmpc.runtime.wire import (
    HEADER,
    MAGIC,
    SIZES,
    SIZES_BY_VERSION,
    VERSION,
    Command,
    CommandFlag,
    Error,
    ErrorCode,
    Heartbeat,
    Hello,
    HelloAck,
    MsgType,
    ProtocolError,
    Sensor,
    SensorFlag,
    _newer,
    decode,
    encode,
    encode_command,
    encode_error,
    encode_hello,
    encode_hello_ack,
    encode_sensor,
    parse_rig_url,
)

LOOPBACK = "127.0.0.1"
DT = 0.01


# ---------------------------------------------------------------------------------------- helpers
class Sim:
    """A rig-sim child process."""

    def __init__(self, proc: subprocess.Popen, port: int, stderr) -> None:
        self.proc, self.port, self._stderr = proc, port, stderr
        self.url = f"udp://{LOOPBACK}:{port}"
        self.addr = (LOOPBACK, port)

    def terminate(self, timeout: float = 5.0) -> tuple[int, dict]:
        """SIGTERM; the exit status and the stats line."""
        self.proc.send_signal(signal.SIGTERM)
        out, _ = self.proc.communicate(timeout=timeout)
        m = re.search(r"^rig-sim stats (\{.*\})$", out.decode(), re.M)
        assert m, f"no stats line in {out!r}; stderr: {self.stderr()}"
        return self.proc.returncode, json.loads(m.group(1))

    def stderr(self) -> str:
        self._stderr.seek(0)
        return self._stderr.read().decode(errors="replace")


def _read_line(fd: int, timeout: float) -> str:
    buf = b""
    end = time.monotonic() + timeout
    while not buf.endswith(b"\n"):
        remaining = end - time.monotonic()
        if remaining <= 0 or not select.select([fd], [], [], remaining)[0]:
            raise TimeoutError(f"rig-sim printed no line within {timeout} s (got {buf!r})")
        chunk = os.read(fd, 1)
        if not chunk:
            raise EOFError(f"rig-sim exited before announcing its port (got {buf!r})")
        buf += chunk
    return buf.decode()


@contextlib.contextmanager
def rig_sim(*args: str, start_timeout: float = 15.0):
    err = tempfile.TemporaryFile()
    proc = subprocess.Popen(
        [sys.executable, "-m", "fesmpc.runtime.rigsim", "--listen", f"{LOOPBACK}:0", *args],
        stdout=subprocess.PIPE,
        stderr=err,
        stdin=subprocess.DEVNULL,
    )
    try:
        line = _read_line(proc.stdout.fileno(), start_timeout)
        m = re.fullmatch(r"rig-sim listening on 127\.0\.0\.1:(\d+)\n", line)
        assert m, line
        yield Sim(proc, int(m.group(1)), err)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=5)
        proc.stdout.close()
        err.close()


@contextlib.contextmanager
def raw_socket(timeout: float = 0.5):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind((LOOPBACK, 0))
        s.settimeout(timeout)
        yield s
    finally:
        s.close()


def recv_message(sock: socket.socket, kind: type, timeout: float = 1.0):
    """The next message of type ``kind`` on ``sock`` (others skipped)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        sock.settimeout(max(1e-3, end - time.monotonic()))
        try:
            data, addr = sock.recvfrom(2048)
        except TimeoutError:
            break
        msg = decode(data)
        if isinstance(msg, kind):
            return msg, addr
    raise AssertionError(f"no {kind.__name__} within {timeout} s")


def raw_header(magic=MAGIC, version=1, t=MsgType.SENSOR, seq=1) -> bytes:
    return HEADER.pack(magic, version, int(t), 0, seq, 0)


# ---------------------------------------------------------------------------------------- wire format
MESSAGES = [
    Hello(0.01, 0.1, seq=1, stamp_ns=123),
    HelloAck(0.01, 0.85, 0.1, "P1", seq=2, stamp_ns=2**63),
    Sensor(
        42, 0.42, 1.5, -3.25, 41, int(SensorFlag.STIMULATING | SensorFlag.LOCKED), seq=2**32 - 1, stamp_ns=2**64 - 1
    ),
    Command(41, 0.3, 0, seq=7, stamp_ns=99),
    Command(41, 0.0, int(CommandFlag.STOP | CommandFlag.RELEASE), seq=8, stamp_ns=100),
    Heartbeat(seq=9, stamp_ns=5),
    Error(int(ErrorCode.BAD_COMMAND), "u=1.5 outside [0, u_max=1]", seq=3, stamp_ns=4),
    # version 2's motor fields
    HelloAck(0.01, 0.85, 0.1, "P1", seq=2, stamp_ns=1, tau_max_Nm=40.0),
    Sensor(42, 0.42, 1.5, -3.25, 41, 1, seq=3, stamp_ns=2, motor_Nm=-12.5),
    Command(41, 0.3, 0, seq=7, stamp_ns=99, motor_Nm=26.25),
    # version 1, as a version-1 peer sends it
    Hello(0.01, 0.1, seq=1, stamp_ns=123, version=1),
    HelloAck(0.01, 0.85, 0.1, "P1", seq=2, stamp_ns=2, version=1),
    Sensor(42, 0.42, 1.5, -3.25, 41, 1, seq=3, stamp_ns=2, version=1),
    Command(41, 0.3, 0, seq=7, stamp_ns=99, version=1),
    Error(int(ErrorCode.UNSUPPORTED_VERSION), "unsupported version 2", seq=3, stamp_ns=4, version=1),
]


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: type(m).__name__)
def test_encode_decode_round_trip(msg):
    data = encode(msg)
    assert len(data) == SIZES_BY_VERSION[msg.version][MsgType(data[5])]
    assert data[:4] == b"FESM" and data[4] == msg.version and data[6:8] == b"\0\0"
    assert decode(data) == msg


def test_sizes_and_helpers():
    v1 = {"HELLO": 36, "HELLO_ACK": 76, "SENSOR": 56, "COMMAND": 36, "HEARTBEAT": 20, "ERROR": 86}
    assert {t.name: n for t, n in SIZES_BY_VERSION[1].items()} == v1
    # version 2: a float64 more in HELLO_ACK (tau_max_Nm), SENSOR and COMMAND (motor_Nm)
    assert {t.name: n for t, n in SIZES.items()} == v1 | {"HELLO_ACK": 84, "SENSOR": 64, "COMMAND": 44}
    assert VERSION == 2 and SIZES is SIZES_BY_VERSION[2]
    assert decode(encode_hello(5, 0.01, 0.1, stamp_ns=1)) == Hello(0.01, 0.1, 5, 1)
    assert decode(encode_hello_ack(5, 0.01, 1.0, 0.1, "P2", stamp_ns=1)) == HelloAck(0.01, 1.0, 0.1, "P2", 5, 1)
    assert decode(encode_sensor(5, 1, 0.01, 1.0, 2.0, 4, 3, stamp_ns=1)) == Sensor(1, 0.01, 1.0, 2.0, 4, 3, 5, 1)
    assert decode(encode_command(5, 1, 0.5, stamp_ns=1)) == Command(1, 0.5, 0, 5, 1)
    assert decode(encode_error(5, 2, "busy", stamp_ns=1)) == Error(2, "busy", 5, 1)
    # the documented examples: version 1, and version 2 with the motor's torque
    assert encode_sensor(7, 42, 0.42, 1.5, 0.0, 41, 1, stamp_ns=10**9, version=1).hex() == (
        "4645534d0103000007000000"
        "00ca9a3b00000000"
        "2a000000"
        "e17a14ae47e1da3f"
        "000000000000f83f"
        "0000000000000000"
        "29000000"
        "01000000"
    )
    assert encode_sensor(7, 42, 0.42, 1.5, 0.0, 41, 1, stamp_ns=10**9, motor_Nm=-12.5).hex() == (
        "4645534d0203000007000000"
        "00ca9a3b00000000"
        "2a000000"
        "e17a14ae47e1da3f"
        "000000000000f83f"
        "0000000000000000"
        "29000000"
        "01000000"
        "00000000000029c0"
    )
    assert decode(encode_command(5, 1, 0.5, stamp_ns=1, motor_Nm=3.0)).motor_Nm == 3.0
    s = decode(encode_sensor(1, 1, 0, 0, 0, 0, int(SensorFlag.WATCHDOG | SensorFlag.REJECTED)))
    assert s.watchdog_tripped and s.rejected and not s.stimulating and not s.arm_locked


def test_text_fields_are_cut_on_a_character_boundary():
    ack = decode(encode_hello_ack(1, 0.01, 1.0, 0.1, "ä" * 20))  # 40 bytes of UTF-8 into 32
    assert ack.participant == "ä" * 16
    err = decode(encode_error(1, 1, "x" * 100))
    assert err.message == "x" * 64 and err.code_name == "UNSUPPORTED_VERSION"
    assert Error(999, "").code_name == "E999"


def test_encode_rejects_fields_that_do_not_fit():
    with pytest.raises(ValueError, match="cannot encode COMMAND"):
        encode(Command(-1, 0.0, seq=1))
    with pytest.raises(ValueError, match="cannot encode SENSOR"):
        encode(Sensor(0, 0, 0, 0, 0, 0, seq=2**32))
    with pytest.raises(TypeError):
        encode("hello")  # type: ignore[arg-type]
    # version 1 has no motor: a torque is refused, never dropped
    with pytest.raises(ValueError, match=r"COMMAND in version 1, which carries no motor: `motor_Nm` = 5.0"):
        encode(Command(1, 0.0, seq=1, motor_Nm=5.0, version=1))
    with pytest.raises(ValueError, match=r"version 3 is not one of \(1, 2\)"):
        encode(Heartbeat(seq=1, version=3))


def _wrong_sizes():
    for t, n in SIZES.items():
        good = encode(
            next(
                m
                for m in MESSAGES
                if m.version == VERSION
                and isinstance(
                    m,
                    {
                        MsgType.HELLO: Hello,
                        MsgType.HELLO_ACK: HelloAck,
                        MsgType.SENSOR: Sensor,
                        MsgType.COMMAND: Command,
                        MsgType.HEARTBEAT: Heartbeat,
                        MsgType.ERROR: Error,
                    }[t],
                )
            )
        )
        text = f"{t.name} datagram of version {VERSION} must be {n} bytes"
        yield pytest.param(good + b"\0", f"{text}, got {n + 1}", "size", id=f"{t.name}+1")
        if n > HEADER.size:
            yield pytest.param(good[:-1], f"{text}, got {n - 1}", "size", id=f"{t.name}-1")


@pytest.mark.parametrize(
    "data, message, reason",
    [
        pytest.param(b"", "too short for the header: 0 bytes (need 20)", "short", id="empty"),
        pytest.param(b"FESM\x01\x03", "too short for the header: 6 bytes", "short", id="short"),
        pytest.param(raw_header(magic=b"FESX") + bytes(36), "bad magic b'FESX'", "magic", id="magic"),
        pytest.param(
            raw_header(version=3) + bytes(36), "unsupported version 3 (this side speaks 1, 2)", "version", id="version"
        ),
        pytest.param(  # a version-1 SENSOR's size is not version 2's
            raw_header(version=2) + bytes(36), "SENSOR datagram of version 2 must be 64 bytes, got 56", "size", id="v2"
        ),
        pytest.param(
            raw_header(version=0, t=MsgType.HELLO) + bytes(16), "unsupported version 0", "version", id="version0"
        ),
        pytest.param(raw_header(t=9), "unknown message type 9", "type", id="type9"),
        pytest.param(raw_header(t=0), "unknown message type 0", "type", id="type0"),
        *_wrong_sizes(),
    ],
)
def test_decode_names_what_is_wrong(data, message, reason):
    with pytest.raises(ProtocolError, match=re.escape(message)) as info:
        decode(data)
    assert isinstance(info.value, ValueError) and info.value.reason == reason


def test_decode_ignores_reserved_and_keeps_nonfinite_values():
    data = bytearray(encode(MESSAGES[2]))
    data[6:8] = b"\x12\x34"
    assert decode(bytes(data)) == MESSAGES[2]
    s = decode(encode_sensor(1, 3, 0.03, math.nan, math.inf, 0, 0))
    assert math.isnan(s.angle_rad) and s.torque_Nm == math.inf


def test_serial_number_order_wraps():
    assert _newer(1, 0) and _newer(0, 2**32 - 1) and _newer(5, 2**32 - 3)
    assert not _newer(0, 0) and not _newer(0, 1) and not _newer(2**32 - 1, 0)


@pytest.mark.parametrize(
    "url, expected",
    [
        ("udp://127.0.0.1:5005", ("127.0.0.1", 5005)),
        ("udp://rig.lab.example:1", ("rig.lab.example", 1)),
        ("udp://[::1]:65535", ("::1", 65535)),
    ],
)
def test_parse_rig_url(url, expected):
    assert parse_rig_url(url) == expected


@pytest.mark.parametrize(
    "url",
    [
        "127.0.0.1:5005",
        "tcp://h:1",
        "udp://h",
        "udp://:5005",
        "udp://h:0",
        "udp://h:70000",
        "udp://h:50x",
        "udp://::1:5005",
        "udp://[::1]5005",
        "udp://h:-1",
    ],
)
def test_parse_rig_url_rejects(url):
    with pytest.raises(ValueError, match=r"udp://HOST:PORT|port must be in"):
        parse_rig_url(url)


def test_rig_sim_main_rejects_bad_arguments(capsys):
    with pytest.raises(SystemExit) as info:
        rig_sim_main(["--listen", "nonsense"])
    assert info.value.code == 2 and "HOST:PORT" in capsys.readouterr().err
    assert rig_sim_main(["--listen", "127.0.0.1:0", "--watchdog-s", "0.001"]) == 2
    assert "watchdog_s" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------- client vs fake rigs
def test_no_answer_to_hello_gives_a_clear_error():
    with raw_socket() as silent:
        t0 = time.monotonic()
        with pytest.raises(
            RigConnectionError,
            match=r"no answer from the rig at udp://127\.0\.0\.1:\d+ to 3 "
            r"HELLO \(waited 0\.05 s each\)",
        ):
            UdpRig(silent.getsockname(), timeout_s=0.05)
        assert time.monotonic() - t0 < 1.0
        hellos = [decode(silent.recvfrom(100)[0]) for _ in range(3)]
        assert [(h.dt_s, h.watchdog_s, h.seq) for h in hellos] == [(0.01, 0.0, k) for k in (1, 2, 3)]
    free = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    free.bind((LOOPBACK, 0))
    port = free.getsockname()[1]
    free.close()
    with pytest.raises(RigConnectionError, match="nothing is listening there"):
        UdpRig(f"udp://127.0.0.1:{port}", timeout_s=0.05)


class FakeRig:
    """A hand-driven rig on a raw socket, answering the handshake from a thread."""

    def __init__(self, ack: bytes | None = None, first: bytes | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, 0))
        self.sock.settimeout(2.0)
        self.addr = self.sock.getsockname()
        self.peer = None
        self.hello: Hello | None = None
        self._ack = ack if ack is not None else encode_hello_ack(1, 0.01, 0.8, 0.1, "P3")
        self._first = first if first is not None else encode_sensor(2, 100, 1.0, 1.5, 0.0, 0, 0)
        self._thread = threading.Thread(target=self._handshake, daemon=True)
        self._thread.start()

    def _handshake(self) -> None:
        try:
            data, self.peer = self.sock.recvfrom(2048)
        except OSError:
            return
        self.hello = decode(data)
        try:
            self.sock.sendto(self._ack, self.peer)
            if self._first:
                self.sock.sendto(self._first, self.peer)
        except OSError:  # a test that expects the client to give up may close the socket first
            return

    def send(self, data: bytes) -> None:
        self._thread.join(2.0)
        self.sock.sendto(data, self.peer)

    def close(self) -> None:
        self.sock.close()
        self._thread.join(2.0)


def test_client_survives_malformed_datagrams_gaps_and_rig_errors():
    fake = FakeRig()
    rig = None
    try:
        rig = UdpRig(fake.addr, read_timeout_s=0.02)
        assert isinstance(rig, Rig) and rig.true_state() is None
        assert fake.hello == Hello(0.01, 0.0, 1, fake.hello.stamp_ns)
        assert (rig.participant_name, rig.dt, rig.u_max, rig.watchdog_s) == ("P3", 0.01, 0.8, 0.1)
        r = rig.read()
        assert (r.t, r.angle_rad, r.seq, r.fresh) == (1.0, 1.5, 100, True)
        for junk in (
            b"",
            b"garbage",
            raw_header(magic=b"XXXX") + bytes(36),
            raw_header(version=7),
            raw_header(t=42),
            encode_sensor(3, 101, 1.01, 1.4, 0, 0, 0)[:-2],
            encode_hello(4, 0.01, 0.1),
        ):  # a HELLO is valid but unexpected from a rig
            fake.send(junk)
        fake.send(encode_sensor(5, 103, 1.03, 1.3, 0.5, 0, int(SensorFlag.WATCHDOG)))  # 101, 102 lost
        fake.send(encode_sensor(6, 102, 1.02, 9.9, 0.0, 0, 0))  # late, older: dropped
        fake.send(encode_error(7, ErrorCode.BAD_COMMAND, "u=2 outside [0, u_max=0.8]"))
        time.sleep(0.05)
        r = rig.read()
        assert (r.t, r.angle_rad, r.torque_Nm, r.seq, r.fresh) == (1.03, 1.3, 0.5, 103, True)
        assert rig.watchdog_tripped and not rig.stimulating
        t0 = time.monotonic()
        r = rig.read()  # nothing new: the last values, stale, after read_timeout_s
        assert time.monotonic() - t0 < 0.2
        assert (r.angle_rad, r.seq, r.fresh) == (1.3, 103, False)
        st = rig.stats()
        assert st["malformed"] == 6 and st["unexpected"] == 1 and st["seq_gaps"] == 2 and st["reordered"] == 1
        assert st["stale_reads"] == 1 and st["errors_received"] == 1
        kinds = [e["kind"] for e in rig.events]
        assert kinds.count("malformed") == 6 and "rig_watchdog" in kinds and "stale" in kinds
        assert any(e["kind"] == "rig_error" and "BAD_COMMAND" in e["detail"] for e in rig.events)
        assert all({"kind", "detail", "t", "sample"} <= set(e) for e in rig.events)
        # write validates u and answers the last sample read
        for bad in (math.nan, -0.1, 1.5, 0.9):  # 0.9 > the rig's u_max = 0.8
            with pytest.raises(ValueError):
                rig.write(bad)
        rig.write(0.5)
        cmd, _ = recv_message(fake.sock, Command)
        assert (cmd.sample, cmd.u, cmd.flags) == (103, 0.5, 0) and cmd.seq == rig.last_command_seq
        rig.close()
        stops = [recv_message(fake.sock, Command)[0] for _ in range(3)]
        assert all(c.stop and c.release and c.u == 0.0 for c in stops)
        assert len({c.seq for c in stops}) == 3
        rig.close()  # idempotent
        rig.stop_stimulation()  # never raises, even closed
    finally:
        if rig is not None:
            rig.close()
        fake.close()


@pytest.mark.parametrize(
    "ack, message",
    [
        (
            encode_error(1, ErrorCode.BUSY, "busy: session with 10.0.0.2:4000"),
            "refused the session: BUSY: busy: session with 10.0.0.2:4000",
        ),
        (encode_hello_ack(1, 0.02, 1.0, 0.1, "P1"), "runs at dt=0.02 s, the controller at 0.01 s"),
    ],
    ids=["busy", "other-period"],  # the datagrams carry a time stamp: not an id that two collections share
)
def test_connect_refused_or_mismatched(ack, message):
    fake = FakeRig(ack=ack)
    try:
        with pytest.raises(RigConnectionError, match=re.escape(message)):
            UdpRig(fake.addr)
    finally:
        fake.close()


def test_ack_without_samples_is_an_error():
    fake = FakeRig(first=b"")
    try:
        with pytest.raises(RigConnectionError, match="acknowledged the session but sent no sample"):
            UdpRig(fake.addr, timeout_s=0.03)
        # and it released the session it had opened
        cmd, _ = recv_message(fake.sock, Command)
        assert cmd.stop and cmd.release
    finally:
        fake.close()


# ---------------------------------------------------------------------------------------- rig-sim in-process
def test_rig_sim_server_in_process():
    server = RigSimServer("P2", host=LOOPBACK, port=0, watchdog_s=0.05)
    stats: dict = {}
    thread = threading.Thread(target=lambda: stats.update(server.serve(duration_s=3.0)), daemon=True)
    thread.start()
    try:
        with UdpRig(server.address, read_timeout_s=0.015, watchdog_s=0.5) as rig:
            assert rig.participant_name == "P2" and rig.watchdog_s == 0.05  # at most the rig's
            seqs = []
            for _ in range(10):
                r = rig.read()
                seqs.append(r.seq)
                rig.write(0.1)
            assert seqs == list(range(seqs[0], seqs[0] + 10))
    finally:
        server.stop()
        thread.join(3.0)
        server.close()
    assert not thread.is_alive() and stats["sessions"] == 1 and stats["commands"] >= 9


# ---------------------------------------------------------------------------------------- rig-sim process
def test_closed_loop_over_udp_matches_the_in_process_leg():
    n, u_on = 150, 0.4
    with rig_sim("--participant", "P1", "--plant", "exact") as sim:
        rig = UdpRig(sim.url, read_timeout_s=0.015, keep_sensors=1000)
        try:
            assert (rig.participant_name, rig.dt, rig.u_max, rig.watchdog_s) == ("P1", DT, 1.0, 0.1)
            u_of_seq = {0: 0.0}
            readings, arrivals = [], []
            for k in range(n):
                r = rig.read()
                arrivals.append(time.monotonic())
                readings.append(r)
                u = 0.0 if k < 10 else u_on
                rig.write(u)
                u_of_seq[rig.last_command_seq] = u
            st = rig.stats()
        finally:
            rig.close()
        code, sim_stats = sim.terminate()
    assert code == 0
    # readings at 100 Hz, consecutive sample numbers, nothing lost. A stall of this shared 2-core machine longer
    # than the 15 ms read timeout makes one read stale (its sample then comes with the next read): a few are
    # allowed, as the loop's supervisor allows them; what is read fresh is every sample, in order.
    fresh = [r for r in readings if r.fresh]
    assert len(fresh) >= n - 3, n - len(fresh)
    assert [r.seq for r in fresh] == list(range(fresh[0].seq, fresh[0].seq + len(fresh)))
    assert np.allclose(np.diff([r.t for r in fresh]), DT, rtol=0, atol=1e-12)
    periods = np.diff(arrivals)
    assert abs(np.median(periods) - DT) < 1.5e-3, np.median(periods)
    assert abs((arrivals[-1] - arrivals[0]) - (n - 1) * DT) < 0.1
    assert st["seq_gaps"] == 0 and st["malformed"] == 0
    # a constant command: the knee extends (the flexion angle falls), the rig reports stimulation
    angles = np.degrees([r.angle_rad for r in readings])
    assert angles[10] == pytest.approx(angles[0], abs=1e-9) and angles[-1] < angles[10] - 20
    sensors = list(rig.sensors)
    assert all(s.stimulating for s in sensors[12:]) and not any(s.stimulating for s in sensors[:11])
    # the same commands, in process: equal angles. Replay what the rig applied (cmd_seq) ...
    assert [s.sample for s in sensors] == list(range(sensors[0].sample, sensors[0].sample + len(sensors)))
    leg = make_plant(load_participant("P1"), "exact", dt=DT)
    assert leg.read().angle_rad == sensors[0].angle_rad
    for s in sensors[1:]:
        leg.write(u_of_seq[s.cmd_seq])
        assert abs(leg.read().angle_rad - s.angle_rad) <= 1e-9
    # ... which is the command answering the previous sample whenever it arrived in time
    assert st["commands_on_time"] >= 0.9 * (n - 1), st
    if st["commands_late"] == 0 and sim_stats["commands_late"] == 0:
        nominal = make_plant(load_participant("P1"), "exact", dt=DT)
        for k, r in enumerate(readings[1:], start=1):
            nominal.write(0.0 if k - 1 < 10 else u_on)
            assert abs(nominal.read().angle_rad - r.angle_rad) <= 1e-9
    assert sim_stats["sessions"] == 1 and sim_stats["malformed"] == 0 and sim_stats["watchdog_trips"] == 0
    lat, late = sim_stats["command_latency_us"], sim_stats["tick_lateness_us"]
    print(
        f"\nround trip read->write->rig receives [us]: median {lat['median']:.0f}, p99 {lat['p99']:.0f}, "
        f"max {lat['max']:.0f} (n={lat['n']}); rig tick lateness [us]: median {late['median']:.0f}, "
        f"p99 {late['p99']:.0f}, max {late['max']:.0f}; on time {st['commands_on_time']}/{n - 1}"
    )
    assert lat["n"] >= n - 1 and lat["median"] < 5000 and late["median"] < 2000


def test_watchdog_turns_stimulation_off_when_commands_stop():
    wd = 0.1
    with rig_sim("--watchdog-s", str(wd)) as sim:
        rig = UdpRig(sim.url, read_timeout_s=0.015, keep_sensors=1000)
        try:
            for _ in range(20):
                rig.read()
                rig.write(0.3)
            last_answered = rig.read()  # the last command answers this sample ...
            rig.write(0.3)
            t_last = time.monotonic()
            while not rig.watchdog_tripped and time.monotonic() - t_last < 1.0:
                r = rig.read()  # ... then only reads (these send heartbeats: they must not prolong stimulation)
            t_trip = time.monotonic()
            assert rig.watchdog_tripped and not rig.stimulating and r.fresh
            first = next(s for s in rig.sensors if s.watchdog_tripped)
            assert first.t_s - last_answered.t <= wd + 2 * DT + 1e-9, (first.t_s, last_answered.t)
            assert first.t_s - last_answered.t >= wd - 1e-9  # not early either
            assert t_trip - t_last <= wd + 2 * DT + 0.03  # wall clock, read latency included
            for _ in range(5):  # stays off and flagged while commands stay away
                rig.read()
                assert rig.watchdog_tripped and not rig.stimulating and rig.last_sensor.cmd_seq == 0
            rig.read()
            rig.write(0.3)  # commands resume: the flag clears, stimulation on again
            rig.read()
            r = rig.read()
            assert not rig.watchdog_tripped and rig.stimulating
            # total silence (no commands, no heartbeats), stimulation 0: the watchdog trips as well
            rig.write(0.0)
            rig.read()
            mark = rig.last_sensor.sample
            time.sleep(wd + 5 * DT)
            rig.read()
            tripped = [s for s in rig.sensors if s.sample > mark and s.watchdog_tripped]
            assert tripped and tripped[0].sample - mark <= round(wd / DT) + 2
            assert any(e["kind"] == "rig_watchdog" for e in rig.events)
            assert any(e["kind"] == "rig_watchdog_cleared" for e in rig.events)
        finally:
            rig.close()
        code, stats = sim.terminate()
    assert code == 0 and stats["watchdog_trips"] == 2


def test_rig_sim_ignores_malformed_datagrams_and_refuses_other_versions():
    with rig_sim() as sim, raw_socket() as raw:
        rig = UdpRig(sim.url, read_timeout_s=0.015)
        try:
            junk = [
                b"",
                b"x" * 7,
                raw_header(magic=b"MSEF") + bytes(16),
                raw_header(t=17) + bytes(16),
                encode_command(1, 0, 0.5) + b"\0",
                encode_hello(1, 0.01, 0.1)[:-1],
                raw_header(version=3, t=MsgType.COMMAND) + bytes(16),
                encode_sensor(1, 0, 0, 0, 0, 0, 0),
            ]  # valid, but not for a rig (counted apart)
            for k in range(30):
                rig.read()
                rig.write(0.2)
                if k < len(junk):
                    raw.sendto(junk[k], sim.addr)
            # wrong version: ERROR, no session; v1 HELLO from a second controller: BUSY; a command: NO_SESSION
            raw.sendto(raw_header(version=3, t=MsgType.HELLO) + bytes(16), sim.addr)
            err, _ = recv_message(raw, Error)
            assert err.code == ErrorCode.UNSUPPORTED_VERSION and "unsupported version 3" in err.message
            raw.sendto(encode_hello(1, 0.01, 0.1), sim.addr)
            err, _ = recv_message(raw, Error)
            assert err.code == ErrorCode.BUSY
            raw.sendto(encode_command(2, 0, 0.9), sim.addr)
            err, _ = recv_message(raw, Error)
            assert err.code == ErrorCode.NO_SESSION
            raw.sendto(encode_command(3, 0, 0.0, int(CommandFlag.STOP)), sim.addr)  # a stop: never answered
            raw.sendto(encode_hello(4, 0.02, 0.1), sim.addr)  # still BUSY first: another controller is in
            assert recv_message(raw, Error)[0].code == ErrorCode.BUSY
            fresh = []
            for _ in range(20):  # the session went on undisturbed
                fresh.append(rig.read().fresh)
                rig.write(0.2)
            assert all(fresh) and not rig.watchdog_tripped and rig.stimulating
            assert rig.stats()["malformed"] == 0
        finally:
            rig.close()
        # after the release, another controller may connect; a wrong dt is refused
        raw.sendto(encode_hello(5, 0.02, 0.1), sim.addr)
        err, _ = recv_message(raw, Error)
        assert err.code == ErrorCode.BAD_HELLO and "dt=0.01" in err.message
        code, stats = sim.terminate()
    assert code == 0
    assert stats["malformed"] == 7 and stats["unexpected"] == 1 and stats["version_refused"] == 1
    assert stats["busy"] == 2 and stats["sessions"] == 1 and stats["watchdog_trips"] == 0


def test_rig_sim_rejects_bad_commands_and_stops_on_sigterm():
    with rig_sim("--participant", "P3") as sim, raw_socket() as raw:
        raw.sendto(encode_hello(1, 0.0, 0.0), sim.addr)  # a hand-made controller
        ack, _ = recv_message(raw, HelloAck)
        assert (ack.participant, ack.dt_s, ack.watchdog_s) == ("P3", DT, 0.1)
        s, _ = recv_message(raw, Sensor)
        seq = 2

        def command(u: float, flags: int = 0) -> None:
            nonlocal seq
            raw.sendto(encode_command(seq, s.sample, u, flags), sim.addr)
            seq += 1

        def next_sensors(k: int) -> list[Sensor]:
            return [recv_message(raw, Sensor)[0] for _ in range(k)]

        command(0.5)
        got = next_sensors(3)
        assert got[-1].stimulating and got[-1].cmd_seq == seq - 1
        for bad in (1.5, math.nan, -0.2, math.inf):
            command(bad)
            err, _ = recv_message(raw, Error)
            assert err.code == ErrorCode.BAD_COMMAND and "outside [0, u_max=1]" in err.message
            s2 = recv_message(raw, Sensor)[0]
            s2 = recv_message(raw, Sensor)[0]  # (the first may predate the rejection)
            assert s2.rejected and not s2.stimulating and s2.cmd_seq == 0
        command(0.3)
        got = next_sensors(3)
        assert got[-1].stimulating and not got[-1].rejected
        raw.sendto(encode_command(seq - 5, s.sample, 0.9), sim.addr)  # an old seq: dropped (reordered)
        got = next_sensors(3)
        assert got[-1].cmd_seq == seq - 1
        command(0.0, int(CommandFlag.STOP))
        got = next_sensors(2)
        assert not got[-1].stimulating
        command(0.4)
        next_sensors(2)
        code, stats = sim.terminate()  # SIGTERM while stimulating: stimulation off, ERROR SHUTDOWN, exit 0
        err, _ = recv_message(raw, Error)
        assert err.code == ErrorCode.SHUTDOWN
    assert code == 0 and stats["rejected"] == 4 and stats["reordered"] == 1 and stats["stops"] == 1


def test_killed_rig_gives_stale_readings_not_errors():
    read_timeout = 0.005
    with rig_sim() as sim:
        rig = UdpRig(sim.url, read_timeout_s=read_timeout)
        try:
            for _ in range(10):
                rig.read()
                rig.write(0.2)
            sim.proc.kill()
            sim.proc.wait(timeout=5)
            time.sleep(0.02)
            rig.read()  # whatever was still buffered
            worst = 0.0
            readings = []
            for _ in range(20):
                t0 = time.monotonic()
                r = rig.read()
                worst = max(worst, time.monotonic() - t0)
                readings.append(r)
                rig.write(0.2)  # goes nowhere; must not raise either
            assert not any(r.fresh for r in readings)
            assert len({r.seq for r in readings}) == 1 and math.isfinite(readings[-1].angle_rad)
            assert worst < read_timeout + 0.02, worst
            st = rig.stats()
            assert st["stale_reads"] >= 20
            kinds = {e["kind"] for e in rig.events}
            assert "stale" in kinds and "rig_unreachable" in kinds
            rig.stop_stimulation()
        finally:
            rig.close()


def test_spinning_read_is_bounded_and_returns_a_sample_as_it_arrives():
    with pytest.raises(ValueError, match="`spin_s` must be finite and >= 0"):
        UdpRig(("127.0.0.1", 9), spin_s=-1.0, connect=False)
    with pytest.raises(ValueError, match=r"`spin_s` must be in \[0, dt/2\) = \[0, 0.005\) s, got 0.006"):
        UdpRig(("127.0.0.1", 9), spin_s=0.006, connect=False)
    fake = FakeRig()
    rig = None
    try:
        rig = UdpRig(fake.addr, read_timeout_s=0.03, spin_s=0.002)
        assert rig.read().fresh  # the first sample, received during the handshake
        # nothing new: read gives up after read_timeout_s (spinning only around the expected arrival)
        t0 = time.monotonic()
        r = rig.read()
        assert not r.fresh and 0.025 < time.monotonic() - t0 < 0.06
        # a sample arriving while read waits (before, inside and after the spin window) is returned at once
        for delay in (0.004, 0.0105, 0.02):
            seq = rig.read().seq  # stale: the last sample
            sample = seq + 1
            timer = threading.Timer(delay, fake.send, (encode_sensor(sample + 2, sample, 1.0, 1.4, 0.0, 0, 0),))
            t0 = time.monotonic()
            timer.start()
            r = rig.read()
            waited = time.monotonic() - t0
            timer.join()
            assert r.fresh and r.seq == sample and r.angle_rad == 1.4
            assert delay - 1e-3 < waited < delay + 0.01, (delay, waited)
    finally:
        if rig is not None:
            rig.close()
        fake.close()


def test_rig_sim_takes_arrival_times_from_the_kernel_not_from_when_it_reads():
    from fesmpc.runtime.rigsim import RigSimServer

    server = RigSimServer("P1")
    try:
        if not server._rx_stamps:
            pytest.skip("no kernel receive time stamps on this platform (the server waits on its socket)")
        seen = []
        server._handle = lambda data, addr, now: seen.append((data, now))
        with raw_socket() as client:
            # Linux switches receive time-stamping on a little after the first socket asks (deferred work):
            # until then datagrams are stamped when read. A server asks at start, long before a session.
            time.sleep(0.05)
            t_sent = time.monotonic_ns()
            client.sendto(b"first", server.address)
            time.sleep(0.03)
            client.sendto(b"second", server.address)
            time.sleep(0.01)
            server._drain()  # read 10 and 40 ms after the datagrams arrived
        assert [d for d, _ in seen] == [b"first", b"second"]
        (_, first), (_, second) = seen
        assert abs(first - t_sent) < 3e6, (first - t_sent) / 1e6  # within 3 ms of sending, not 40 ms later
        assert 0.025e9 < second - first < 0.04e9
    finally:
        server.close()


def test_spin_baseline_restarts_after_a_glitched_or_restarted_rig_clock():
    fake = FakeRig(first=encode_sensor(2, 100, 1.0, 1.5, 0.0, 0, 0))
    rig = None
    try:
        rig = UdpRig(fake.addr, read_timeout_s=0.02)
        rig.read()
        normal = rig._arrival_offset
        for seq, sample, t_s in ((3, 101, 1.01 + 1e6), (4, 102, 1.02), (5, 103, math.inf), (6, 104, 1.04)):
            fake.send(encode_sensor(seq, sample, t_s, 1.5, 0.0, 0, 0))
            assert rig.read().seq == sample
            if sample == 101:
                assert rig._arrival_offset < normal - 1e5  # followed the jump at once ...
            else:  # ... and came back at the next sample; an infinite stamp is ignored
                assert abs(rig._arrival_offset - normal) < 0.05
    finally:
        if rig is not None:
            rig.close()
        fake.close()


def test_rig_sim_answers_a_hello_between_sessions_even_at_a_slow_tick():
    from fesmpc.runtime.rigsim import RigSimServer
    from fesmpc.runtime.wire import CommandFlag, HelloAck, encode_command, encode_hello

    server = RigSimServer("P1", dt=0.5, watchdog_s=1.0)
    thread = threading.Thread(target=server.serve, kwargs={"duration_s": 6.0}, daemon=True)
    thread.start()
    try:
        for session in range(3):  # after the first, each HELLO comes at some point between two ticks 0.5 s apart
            with raw_socket(timeout=1.0) as ctl:
                t0 = time.monotonic()
                ctl.sendto(encode_hello(1, 0.5, 0.0), server.address)
                while True:
                    msg = decode(ctl.recvfrom(2048)[0])
                    if isinstance(msg, HelloAck):
                        break
                assert time.monotonic() - t0 < 0.1, (session, time.monotonic() - t0)
                time.sleep(0.2 + 0.15 * session)
                ctl.sendto(encode_command(2, 0, 0.0, int(CommandFlag.STOP | CommandFlag.RELEASE)), server.address)
                time.sleep(0.6)  # the release is read at the next tick
    finally:
        server.stop()
        thread.join(5)
        server.close()


def test_rig_sim_arrival_times_survive_a_wall_clock_step(monkeypatch):
    from fesmpc.runtime.rigsim import RigSimServer

    server = RigSimServer("P1")
    try:
        if not server._rx_stamps:
            pytest.skip("no kernel receive time stamps on this platform")
        seen = []
        server._handle = lambda data, addr, now: seen.append(now)
        with raw_socket() as client:
            time.sleep(0.05)  # time-stamping switched on (see the test above)
            client.sendto(b"x", server.address)
            time.sleep(0.01)
            real = time.time_ns
            monkeypatch.setattr(time, "time_ns", lambda: real() - 5_000_000_000)  # the wall clock stepped back
            before = time.monotonic_ns()
            server._drain()
            monkeypatch.undo()
        # converted naively the arrival would lie 5 s in the future (blinding the watchdog for 5 s)
        assert before <= seen[0] <= time.monotonic_ns()
    finally:
        server.close()
