"""The knee motor through the UDP rig protocol (version 2; ``docs/rig-protocol.md``): the command's torque
reaches the rig-sim's hybrid leg and comes back in SENSOR; what a rig must refuse it refuses with both
actuators off; the two sides' versions are negotiated (a version-1 rig keeps working for stimulation-only
sessions, and a motor session on it is a clear error); a hybrid protocol runs end to end through ``fesmpc run
--rig udp://...``; and a controller killed mid-session leaves the rig-sim to zero both actuators within its
watchdog."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from fesmpc.model import load_participant
from fesmpc.runtime.rigsim import RigSimServer
from fesmpc.runtime.udp import RigConnectionError, UdpRig
from fesmpc.runtime.wire import (
    ErrorCode,
    HelloAck,
    Sensor,
    decode,
    encode_command,
    encode_hello,
)

DT = 0.01
LOAD_KG = 15.0 * 0.45359237


class Server:
    """A RigSimServer serving in a thread of this process."""

    def __init__(self, **kw) -> None:
        self.rig = RigSimServer("P1", port=0, session_timeout_s=2.0, **kw)
        self.url = f"udp://127.0.0.1:{self.rig.address[1]}"
        self.thread = threading.Thread(target=self.rig.serve, daemon=True)
        self.thread.start()

    def close(self) -> dict:
        self.rig.stop()
        self.thread.join(timeout=5)
        stats = self.rig.stats()
        self.rig.close()
        return stats


@pytest.fixture
def motor_rig():
    s = Server(motor=True, m_load=LOAD_KG)
    yield s
    s.close()


def test_a_motor_session_sends_the_torque_and_reads_it_back(motor_rig):
    with UdpRig(motor_rig.url, motor=True, read_timeout_s=0.05) as rig:
        assert rig.version == 2 and rig.inputs == ("stim", "motor_Nm")
        assert rig.tau_max_Nm == load_participant("P1").motor.tau_max_Nm
        start = rig.read().angle_rad
        for _ in range(40):
            rig.write(0.2, 30.0, motor_Nm=15.0)
            rig.read()
        s = rig.last_sensor
        assert s is not None and s.version == 2 and s.motor_Nm == 15.0 and s.stimulating
        # the torque moved the leg (positive extends: the flexion angle falls)
        assert s.angle_rad < start - 0.05
        with pytest.raises(ValueError, match=r"motor torque must be finite and within \+-40 N m"):
            rig.write(0.2, 30.0, motor_Nm=41.0)


def test_a_torque_beyond_the_rigs_bound_is_refused_with_both_actuators_off(motor_rig):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        raw.settimeout(1.0)
        addr = ("127.0.0.1", motor_rig.rig.address[1])
        raw.sendto(encode_hello(1, DT, 0.0), addr)
        ack = None
        while not isinstance(ack, HelloAck):
            ack = decode(raw.recv(256))
        assert ack.tau_max_Nm == 40.0
        raw.sendto(encode_command(2, 0, 0.3, motor_Nm=10.0), addr)
        time.sleep(0.05)
        assert motor_rig.rig._tau == 10.0 and motor_rig.rig._u == 0.3
        raw.sendto(encode_command(3, 1, 0.3, motor_Nm=55.0), addr)
        err = None
        while err is None or isinstance(err, Sensor):
            err = decode(raw.recv(256))
        assert err.code == ErrorCode.BAD_COMMAND and "motor_Nm=55.0 outside [-40, 40]" in err.message
        assert motor_rig.rig._tau == 0.0 and motor_rig.rig._u == 0.0  # both off, not clipped


def test_a_rig_without_a_motor_or_speaking_version_1_refuses_a_motor_session_by_name():
    plain, old = Server(), Server(versions=(1,))
    try:
        with pytest.raises(RigConnectionError, match=r"has no knee motor .*rig-sim --motor"):
            UdpRig(plain.url, motor=True)
        with pytest.raises(RigConnectionError, match=r"speaks protocol version 1, which has no knee motor"):
            UdpRig(old.url, motor=True)
        # a stimulation-only session on the version-1 rig: spoken to in version 1, and it works
        with UdpRig(old.url, read_timeout_s=0.05) as rig:
            assert rig.version == 1 and rig.inputs == ("stim",)
            rig.read()
            for _ in range(20):
                rig.write(0.2, 30.0)
                rig.read()
            assert rig.last_sensor.version == 1 and rig.last_sensor.stimulating
            assert any(e["kind"] == "protocol_version" for e in rig.events)
    finally:
        plain.close()
        assert old.close()["version_refused"] == 2  # each session's version-2 HELLO, once


def test_a_version_1_controller_on_a_motor_rig_gets_a_stimulation_only_session(motor_rig):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        raw.settimeout(1.0)
        raw.sendto(encode_hello(1, DT, 0.0, version=1), ("127.0.0.1", motor_rig.rig.address[1]))
        ack = decode(raw.recv(256))
        assert isinstance(ack, HelloAck) and ack.version == 1 and ack.tau_max_Nm == 0.0
        raw.sendto(encode_command(2, 0, 0.2, version=1), ("127.0.0.1", motor_rig.rig.address[1]))
        s = None
        while not isinstance(s, Sensor) or s.cmd_seq != 2:
            s = decode(raw.recv(256))
        assert s.version == 1 and s.stimulating


def _rig_sim_process(tmp_path: Path, *extra: str) -> tuple[subprocess.Popen, int, Path]:
    trace = tmp_path / "trace.csv"
    proc = subprocess.Popen(
        [sys.executable, "-m", "fesmpc.runtime.rigsim", "--listen", "127.0.0.1:0", "--participant", "P1",
         "--trace", str(trace), "--quiet", "--motor", "--load-kg", str(LOAD_KG), "--fatigue", *extra],
        stdout=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    line = proc.stdout.readline()
    assert line.startswith("rig-sim listening on "), line
    return proc, int(line.rsplit(":", 1)[1]), trace


def _short_hybrid(tmp_path: Path, seconds: float) -> str:
    p = tmp_path / "short-hybrid.toml"
    p.write_text(
        f'name = "short-hybrid"\nduration_s = {seconds}\nreference = [[2.0, 40.0]]\nload_lb = 15.0\n'
        "fatigue = true\nmotor = true\n\n[windows]\ntransient = [[2.0, 5.0]]\n"
        f"steady = [[5.0, {seconds}]]\ncurrent = [2.0, {seconds}]\n",
        encoding="utf-8",
    )
    return str(p)


def _trace(path: Path) -> np.ndarray:
    rows = [line.split(",") for line in path.read_text().splitlines() if line.count(",") == 4]
    return np.array(rows, dtype=float).reshape(-1, 5)  # tick, monotonic [s], u, watchdog, motor [N m]


def test_a_hybrid_protocol_runs_through_rig_sim_and_a_killed_controller_leaves_both_actuators_off(tmp_path):
    rig, port, trace = _rig_sim_process(tmp_path)
    try:
        proto = _short_hybrid(tmp_path, 6.0)
        done = subprocess.run(
            [sys.executable, "-m", "fesmpc", "run", proto, "--controller", "hybrid-nmpc", "--rig",
             f"udp://127.0.0.1:{port}", "--json"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        m = json.loads(done.stdout)
        assert max(m["ssrms_deg"]) < 1.0 and m["motor_rms_Nm"] > 5.0 and m["rms_current_mA"] > 0.0
        applied = _trace(trace)
        assert np.abs(applied[:, 4]).max() > 5.0  # the rig applied the motor's torque
        # now a session killed mid-way: the rig's watchdog (0.1 s) zeroes both actuators by itself
        log = tmp_path / "killed.jsonl"
        proc = subprocess.Popen(
            [sys.executable, "-m", "fesmpc", "run", _short_hybrid(tmp_path, 30.0), "--controller", "hybrid-nmpc",
             "--rig", f"udp://127.0.0.1:{port}", "--log", str(log)],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (log.exists() and log.read_text().count('"sample"') >= 350):
            time.sleep(0.05)
        live = _trace(trace)
        assert np.abs(live[-50:, 4]).min() > 5.0 and live[-50:, 2].min() > 0.0  # both working when killed
        proc.send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        proc.wait(timeout=10)
        time.sleep(0.4)
        after = _trace(trace)
        after = after[after[:, 1] > t_kill + 0.1 + 2 * DT]
        assert len(after) and np.all(after[:, 2] == 0.0) and np.all(after[:, 4] == 0.0) and after[-1, 3] == 1
    finally:
        rig.send_signal(signal.SIGTERM)
        try:
            rig.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            rig.kill()


def test_a_late_second_refusal_does_not_undo_the_fall_back_to_version_1():
    """A version-1 rig that answers late: both version-2 HELLOs are refused after the client has sent two; the
    second refusal, arriving after the fall-back, is the answer to the old HELLO, not to the version-1 one."""
    from fesmpc.runtime.wire import encode_error, encode_hello_ack, encode_sensor

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as fake:
        fake.bind(("127.0.0.1", 0))
        fake.settimeout(3.0)

        def serve() -> None:
            seen = []
            while True:
                try:
                    data, addr = fake.recvfrom(256)
                except OSError:
                    return
                if data[4] == 2 and len([d for d in seen if d[4] == 2]) < 2:
                    seen.append(data)
                    if len(seen) == 2:  # refuse both at once, late
                        for i in (1, 2):
                            fake.sendto(encode_error(i, ErrorCode.UNSUPPORTED_VERSION, "version 2", version=1), addr)
                elif data[4] == 1 and data[5] == 1:  # the version-1 HELLO
                    fake.sendto(encode_hello_ack(3, DT, 1.0, 0.1, "P1", version=1), addr)
                    fake.sendto(encode_sensor(4, 0, 0.0, 1.0, 0.0, 0, 0, version=1), addr)
                    return

        t = threading.Thread(target=serve, daemon=True)
        t.start()
        rig = UdpRig(f"udp://127.0.0.1:{fake.getsockname()[1]}", timeout_s=0.08, attempts=4, read_timeout_s=0.05)
        try:
            assert rig.version == 1 and rig.connected
        finally:
            rig.close()
        t.join(timeout=3)


def test_a_version_1_rig_drops_a_version_2_command_but_obeys_a_stop():
    old = Server(versions=(1,))
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            raw.settimeout(1.0)
            addr = ("127.0.0.1", old.rig.address[1])
            raw.sendto(encode_hello(1, DT, 0.0, version=1), addr)
            assert isinstance(decode(raw.recv(256)), HelloAck)
            raw.sendto(encode_command(2, 0, 0.1, version=2), addr)  # not this session's version
            time.sleep(0.05)
            assert old.rig._u == 0.0
            raw.sendto(encode_command(3, 0, 0.1, version=1), addr)
            time.sleep(0.05)
            assert old.rig._u == 0.1
            raw.sendto(encode_command(4, 0, 0.0, 1, version=2), addr)  # a STOP: obeyed in any version
            time.sleep(0.05)
            assert old.rig._u == 0.0
    finally:
        assert old.close()["malformed"] == 1
