"""An emulated Hasomed P24 speaking ScienceMode4 (general and mid-level commands) on a pseudo-terminal.

Byte layouts follow what the ``science-mode-4`` package (0.0.23) sends and expects (its packet classes were
read for the layouts only; the framing and the device's behaviour are written here), and
``docs/rig.md``. What the device does, as emulated:

* **Framing**: ``F0 | 81 lenH^55 | 81 lenL^55 | 81 crcH^55 | 81 crcL^55 | stuffed payload | 0F``. The payload is
  a 16-bit big-endian word ``packet number << 10 | command`` followed by the command data; CRC-16/XMODEM
  over the stuffed payload; the length field is the length of the whole frame, start and stop bytes included
  (stuffed payload + 10), as the package builds it. Packet numbers 0-63; the answer to command ``c`` is
  ``c + 1`` with the same number.
* **General layer** (what ``DeviceP24.initialize()`` sends): GetStimStatus (62 → 63: result, stim status
  0 none / 1 low level / 2 mid level initialised / 3 mid level running, high voltage 6 = on), GetDeviceId
  (52 → 53: result, 10 ASCII bytes), GetExtendedVersion (68 → 69: result, firmware x.y.z, ScienceMode x.y.z,
  4-byte hash, hash type, hash valid), Reset (58 → 59). Low-level Stop (4 → 5) is answered; any other command
  gets UnknownCommand (67) with result 11 (invalid command).
* **Mid level**: ``Ml_init`` (30, one byte "stop all channels on any error") → initialised; ``Ml_update``
  (32: a byte of active channels, bit 0 = channel 1, then per active channel ``ramp | (points - 1) << 4``,
  a big-endian 16-bit ``period * 2 << 1`` (period in ms; bit 0 set: ``period * 4``), and per point a
  big-endian 32-bit ``duration [us] << 20 | (2 * current [mA] + 300) << 10``) → running; ``Ml_stop`` (34) →
  nothing initialised; ``Ml_get_current_data`` (36, data selection 4) → result, 4, a byte of channels
  stimulating, 4 bytes of channel states (4 bits each, channel 1 in the low nibble of the first: 0 ok,
  1 electrode error, 2 pulse timeout, 3 low current). An update before ``Ml_init`` is answered 7 (not
  initialised); out-of-range values or a wrong length: 2 (parameter error). Results are one byte
  (0 = no error).
* **Pulses**: each channel pulses at its own period; its delivered current (the largest magnitude of its
  points, in 0.5 mA steps as encoded) changes only at its pulses; :meth:`delivered_mA` and ``on_pulse`` show
  it.
* **Watchdog**: no valid packet for ``watchdog_s`` (about 2 s) while the mid level is initialised or running:
  all stimulation stops and the mid level is de-initialised (an update is then answered "not initialised").

Fault kinds (:meth:`inject`, or ``faults=`` at construction) and what each does on the wire:

``no_ack``
    Commands are acted on (the watchdog is fed) but nothing is answered. Until cleared (or ``count``).
``error_ack``
    The next command (``count`` of them) is not acted on and is answered with result ``code`` (default 1,
    transfer error; e.g. 2 parameter error, 21 busy), its other fields zero.
``late_ack``
    The next answer (``count`` of them) comes ``delay_s`` late (default 0.3 s; the library waits 5 s).
``electrode``, ``pulse_timeout``, ``low_current``
    At the channel's first pulse at or after the fault's time, its state in the current data becomes 1, 2 or 3
    and it stops pulsing (all channels stop if ``Ml_init`` asked to stop on all errors). Nothing is pushed:
    the driver sees it in its next ``Ml_get_current_data``. The state stays until ``Ml_init`` or ``Ml_stop``.
``silent``
    As if unplugged: nothing received is acted on (still recorded, flagged ``ignored``), nothing is sent; the
    watchdog stops stimulation after 2 s.
``garbled``
    Before the next answer (``count`` of them) the device sends 3-12 bytes of line noise (never F0 or 0F) and
    a well-framed packet with a wrong checksum.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from ._framing import (
    ESC,
    KEY,
    START,
    STOP,
    StuffingError,
    crc16_xmodem,
    stuff,
    stuffed_byte,
    unstuff,
)
from .faults import ANSWER_FAULTS, FaultSpec
from .pty_device import PtyDevice, PulseCallback

__all__ = ["SM4_COMMANDS", "SM4_FAULTS", "P24Emulator", "Sm4Packet", "sm4_frame"]

#: Command numbers of ScienceMode4 the emulator knows.
SM4_COMMANDS: dict[str, int] = {
    "LowLevelStop": 4,
    "LowLevelStopAck": 5,
    "MidLevelInit": 30,
    "MidLevelInitAck": 31,
    "MidLevelUpdate": 32,
    "MidLevelUpdateAck": 33,
    "MidLevelStop": 34,
    "MidLevelStopAck": 35,
    "MidLevelGetCurrentData": 36,
    "MidLevelGetCurrentDataAck": 37,
    "GetDeviceId": 52,
    "GetDeviceIdAck": 53,
    "Reset": 58,
    "ResetAck": 59,
    "GetStimStatus": 62,
    "GetStimStatusAck": 63,
    "GeneralError": 66,
    "UnknownCommand": 67,
    "GetExtendedVersion": 68,
    "GetExtendedVersionAck": 69,
}
_C = SM4_COMMANDS

#: Fault kinds the P24 emulator shows.
SM4_FAULTS: tuple[str, ...] = ANSWER_FAULTS + ("electrode", "pulse_timeout", "low_current")

_CHANNEL_STATE = {"electrode": 1, "pulse_timeout": 2, "low_current": 3}
_OK, _TRANSFER, _PARAMETER, _PROTOCOL, _NOT_INITIALISED, _INVALID_CMD = 0, 1, 2, 3, 7, 11
_NONE, _LOW_LEVEL, _MID_INIT, _MID_RUNNING = 0, 1, 2, 3
_N_CHANNELS = 8
#: Length of each answer's data (an error answer is padded with zeros to it).
_ACK_LEN = {
    _C["GetDeviceIdAck"]: 11,
    _C["GetStimStatusAck"]: 3,
    _C["GetExtendedVersionAck"]: 13,
    _C["MidLevelGetCurrentDataAck"]: 7,
}


@dataclass(frozen=True)
class Sm4Packet:
    """A ScienceMode4 packet, unstuffed.

    Attributes
    ----------
    command : int
        Command number (10 bits; see :data:`SM4_COMMANDS`).
    number : int
        Packet number (0-63).
    data : bytes
        Command data.
    """

    command: int
    number: int
    data: bytes


def sm4_frame(command: int, number: int, data: bytes = b"") -> bytes:
    """Build a ScienceMode4 frame.

    Parameters
    ----------
    command : int
        Command number (0-1023).
    number : int
        Packet number (0-63).
    data : bytes
        Command data.

    Returns
    -------
    bytes
        The frame, from start byte to stop byte.
    """
    word = ((number & 0x3F) << 10) | (command & 0x3FF)
    payload = stuff(word.to_bytes(2, "big") + bytes(data))
    length = len(payload) + 10
    crc = crc16_xmodem(payload)
    return (
        bytes((START,))
        + stuffed_byte(length >> 8)
        + stuffed_byte(length)
        + stuffed_byte(crc >> 8)
        + stuffed_byte(crc)
        + payload
        + bytes((STOP,))
    )


@dataclass
class _Channel:
    period_s: float
    current_mA: float
    width_us: int
    next_s: float


class P24Emulator(PtyDevice[Sm4Packet]):
    """An emulated P24 (ScienceMode4, mid level) on a pseudo-terminal; see the module docstring for what it
    does and for the fault kinds.

    Parameters
    ----------
    on_pulse : callable or None
        Called as ``on_pulse(t_s, currents_mA)`` at each pulse of any channel (monotonic time of the pulse
        [s]; current per channel from then on, channel 1 first [mA]), from the device thread.
    faults : sequence of FaultSpec
        Faults to arm at :meth:`start` (``after_s`` counts from it).
    watchdog_s : float
        Longest time without a valid packet before the device stops by itself [s] (device: about 2).
    ack_delay_s : float
        Time from a command to its answer [s].
    start_latency_s : float
        Time from an update that switches a channel on to its first pulse [s].
    device_id : str
        Device id sent in the answer to GetDeviceId (at most 10 ASCII characters).
    firmware_version : tuple of int
        Firmware version (major, minor, revision) sent in GetExtendedVersion's answer.
    science_mode_version : tuple of int
        ScienceMode version (major, minor, revision) sent there.
    seed : int
        Seed of the line noise of the ``garbled`` fault.
    """

    name = "P24"

    def __init__(
        self,
        *,
        on_pulse: PulseCallback | None = None,
        faults: Sequence[FaultSpec] = (),
        watchdog_s: float = 2.0,
        ack_delay_s: float = 0.002,
        start_latency_s: float = 0.005,
        device_id: str = "EMUP240001",
        firmware_version: tuple[int, int, int] = (1, 0, 0),
        science_mode_version: tuple[int, int, int] = (4, 0, 0),
        seed: int = 0,
    ) -> None:
        super().__init__(
            n_channels=_N_CHANNELS,
            ack_delay_s=ack_delay_s,
            on_pulse=on_pulse,
            faults=faults,
            fault_kinds=SM4_FAULTS,
            seed=seed,
        )
        if watchdog_s <= 0 or start_latency_s < 0:
            raise ValueError("watchdog_s must be > 0 and start_latency_s >= 0")
        ident = device_id.encode("ascii")
        if len(ident) > 10:
            raise ValueError(f"device_id has at most 10 characters, got {device_id!r}")
        self.watchdog_s = watchdog_s
        self.start_latency_s = start_latency_s
        self.device_id = device_id
        self._ident = ident.ljust(10, b"\x00")
        self._versions = bytes(firmware_version) + bytes(science_mode_version)
        self._status = _NONE
        self._stop_on_all_errors = False
        self._channels: dict[int, _Channel] = {}
        self._states = [0] * _N_CHANNELS
        self._last_valid_s = math.nan
        self._watchdog_tripped = False
        self._watchdog_trips = 0
        self._watchdog_stops = 0
        self._stop_acked = False
        self._number = 0

    # ----------------------------------------------------------------------------------------- state
    @property
    def stim_status(self) -> int:
        """0 nothing initialised, 1 low level initialised, 2 mid level initialised, 3 mid level running."""
        with self._lock:
            return self._status

    @property
    def stimulating(self) -> bool:
        """Whether any channel is pulsing."""
        with self._lock:
            return bool(self._channels)

    @property
    def active_channels(self) -> tuple[int, ...]:
        """Channels pulsing now (counting from 1)."""
        with self._lock:
            return tuple(sorted(self._channels))

    @property
    def channel_states(self) -> tuple[int, ...]:
        """State of each channel as reported in the current data (0 ok, 1 electrode error, 2 pulse timeout,
        3 low current), channel 1 first."""
        with self._lock:
            return tuple(self._states)

    @property
    def periods_s(self) -> dict[int, float]:
        """Pulse period of each pulsing channel (channel from 1 → period [s])."""
        with self._lock:
            return {ch: c.period_s for ch, c in self._channels.items()}

    @property
    def pulse_width_us(self) -> dict[int, int]:
        """Total pulse duration (sum of its points) of each pulsing channel (channel from 1 → [us])."""
        with self._lock:
            return {ch: c.width_us for ch, c in self._channels.items()}

    @property
    def stop_on_all_errors(self) -> bool:
        """What the last ``Ml_init`` asked: stop every channel on any channel's error."""
        with self._lock:
            return self._stop_on_all_errors

    @property
    def watchdog_tripped(self) -> bool:
        """Whether the device ever stopped by itself for want of packets since :meth:`start`."""
        with self._lock:
            return self._watchdog_tripped

    @property
    def watchdog_stops(self) -> int:
        """Watchdog trips that stopped stimulation (the controller went quiet mid-session) [-]."""
        with self._lock:
            return self._watchdog_stops

    @property
    def watchdog_trips(self) -> int:
        """How many times it did."""
        with self._lock:
            return self._watchdog_trips

    @property
    def stop_acked(self) -> bool:
        """Whether an ``Ml_stop`` was acknowledged (sent "ok") since the mid level was last initialised."""
        with self._lock:
            return self._stop_acked

    # ----------------------------------------------------------------------------------------- parsing
    def _parse(self, raw: bytes) -> tuple[Sm4Packet | None, str]:
        if len(raw) < 12:
            return None, "short"
        if any(raw[i] != ESC for i in (1, 3, 5, 7)):
            return None, "header"
        length = (raw[2] ^ KEY) << 8 | (raw[4] ^ KEY)
        crc = (raw[6] ^ KEY) << 8 | (raw[8] ^ KEY)
        body = raw[9:-1]
        try:
            payload = unstuff(body)
        except StuffingError:
            return None, "escape"
        if len(payload) < 2:
            return None, "short"
        word = payload[0] << 8 | payload[1]
        packet = Sm4Packet(word & 0x3FF, word >> 10, payload[2:])
        if length != len(raw):
            return packet, "length"
        if crc16_xmodem(body) != crc:
            return packet, "crc"
        return packet, ""

    def _bad_frame(self) -> bytes:
        frame = sm4_frame(_C["GeneralError"], self._number, b"\x00")
        wrong = (frame[8] ^ KEY) ^ 0x01  # the right checksum with its lowest bit flipped
        return frame[:7] + stuffed_byte(wrong) + frame[9:]

    # ------------------------------------------------------------------------------------- the commands
    def _answer(self, packet: Sm4Packet, result: int, t_s: float, extra: bytes = b"") -> bool:
        ack = packet.command + 1
        data = bytes((result & 0xFF,)) + extra
        data = data.ljust(_ACK_LEN.get(ack, 1), b"\x00")
        before = self._suppressed
        self._number = packet.number
        self._reply(sm4_frame(ack, packet.number, data), t_s)
        return self._suppressed == before

    def _handle_invalid(self, packet: Sm4Packet | None, error: str, t_s: float) -> None:
        if packet is not None and packet.command in self._handlers():
            self._answer(packet, _TRANSFER, t_s)

    def _handlers(self) -> dict[int, object]:
        return {
            _C["GetDeviceId"]: self._get_device_id,
            _C["Reset"]: self._reset,
            _C["GetStimStatus"]: self._get_stim_status,
            _C["GetExtendedVersion"]: self._get_version,
            _C["LowLevelStop"]: self._low_level_stop,
            _C["MidLevelInit"]: self._ml_init,
            _C["MidLevelUpdate"]: self._ml_update,
            _C["MidLevelStop"]: self._ml_stop,
            _C["MidLevelGetCurrentData"]: self._ml_current_data,
        }

    def _handle_packet(self, packet: Sm4Packet, t_s: float) -> None:
        self._last_valid_s = t_s
        handler = self._handlers().get(packet.command)
        if handler is None:
            self._reply(sm4_frame(_C["UnknownCommand"], packet.number, bytes((_INVALID_CMD,))), t_s)
            return
        forced = self._error_code(t_s, _TRANSFER)
        if forced is not None:
            self._answer(packet, forced, t_s)
            return
        handler(packet, t_s)  # type: ignore[operator]

    def _get_device_id(self, packet: Sm4Packet, t_s: float) -> None:
        self._answer(packet, _OK, t_s, self._ident)

    def _get_version(self, packet: Sm4Packet, t_s: float) -> None:
        self._answer(packet, _OK, t_s, self._versions + bytes(6))

    def _get_stim_status(self, packet: Sm4Packet, t_s: float) -> None:
        self._answer(packet, _OK, t_s, bytes((self._status, 6 if self._status == _MID_RUNNING else 0)))

    def _reset(self, packet: Sm4Packet, t_s: float) -> None:
        self._stop_all(t_s)
        self._status = _NONE
        self._answer(packet, _OK, t_s)

    def _low_level_stop(self, packet: Sm4Packet, t_s: float) -> None:
        if self._status == _LOW_LEVEL:
            self._status = _NONE
        self._answer(packet, _OK, t_s)

    def _ml_init(self, packet: Sm4Packet, t_s: float) -> None:
        if len(packet.data) != 1 or packet.data[0] > 1:
            self._answer(packet, _PARAMETER, t_s)
            return
        if self._status == _LOW_LEVEL:
            self._answer(packet, _PROTOCOL, t_s)
            return
        self._stop_all(t_s)
        self._states = [0] * _N_CHANNELS
        self._stop_on_all_errors = bool(packet.data[0])
        self._status = _MID_INIT
        self._stop_acked = False
        self._answer(packet, _OK, t_s)

    def _ml_update(self, packet: Sm4Packet, t_s: float) -> None:
        if self._status not in (_MID_INIT, _MID_RUNNING):
            self._answer(packet, _NOT_INITIALISED, t_s)
            return
        parsed = self._parse_update(packet.data)
        if parsed is None:
            self._answer(packet, _PARAMETER, t_s)
            return
        currents = list(self.delivered_mA(t_s))
        for ch in [c for c in self._channels if c not in parsed]:
            del self._channels[ch]
            currents[ch - 1] = 0.0
        for ch, (period_s, current, width) in parsed.items():
            old = self._channels.get(ch)
            nxt = old.next_s if old else t_s + self.start_latency_s
            self._channels[ch] = _Channel(period_s, current, width, nxt)
        self._set_delivered(t_s, tuple(currents))
        self._status = _MID_RUNNING if parsed else _MID_INIT
        self._answer(packet, _OK, t_s)

    @staticmethod
    def _parse_update(data: bytes) -> dict[int, tuple[float, float, int]] | None:
        """Channel (from 1) → (period [s], current [mA], total duration [us]); None on a parameter error."""
        if not data:
            return None
        mask, i, out = data[0], 1, {}
        for ch in range(1, _N_CHANNELS + 1):
            if not mask >> (ch - 1) & 1:
                continue
            if i + 3 > len(data):
                return None
            n_points = (data[i] >> 4) + 1
            word = data[i + 1] << 8 | data[i + 2]
            period_ms = (word >> 1) / (4.0 if word & 1 else 2.0)
            i += 3
            if i + 4 * n_points > len(data) or not 0.5 <= period_ms <= 2000.0:
                return None
            peak, width = 0.0, 0
            for k in range(n_points):
                point = int.from_bytes(data[i + 4 * k : i + 4 * k + 4], "big")
                current = (((point >> 10) & 0x3FF) - 300) / 2.0
                if abs(current) > 130.0:
                    return None
                peak = max(peak, abs(current))
                width += point >> 20
            i += 4 * n_points
            out[ch] = (period_ms / 1000.0, peak, width)
        return out if i == len(data) else None

    def _ml_stop(self, packet: Sm4Packet, t_s: float) -> None:
        self._stop_all(t_s)
        self._states = [0] * _N_CHANNELS
        self._status = _NONE
        if self._answer(packet, _OK, t_s):
            self._stop_acked = True

    def _ml_current_data(self, packet: Sm4Packet, t_s: float) -> None:
        if packet.data != b"\x04":
            self._answer(packet, _PARAMETER, t_s)
            return
        active = sum(1 << (ch - 1) for ch in self._channels)
        states = sum(s << (4 * k) for k, s in enumerate(self._states)).to_bytes(4, "little")
        self._answer(packet, _OK, t_s, bytes((4, active)) + states)

    # ------------------------------------------------------------------------------------ stimulation
    def _stop_all(self, t_s: float) -> None:
        self._channels.clear()
        self._set_delivered(t_s, (0.0,) * _N_CHANNELS)

    def _pulse_channel(self, ch: int, t_s: float) -> None:
        c = self._channels[ch]
        for kind, state in _CHANNEL_STATE.items():
            if self._faults.take(kind, t_s, channel=ch) is not None:
                self._states[ch - 1] = state
                if self._stop_on_all_errors:
                    self._stop_all(t_s)
                else:
                    del self._channels[ch]
                    currents = list(self.delivered_mA(t_s))
                    currents[ch - 1] = 0.0
                    self._set_delivered(t_s, tuple(currents))
                if not self._channels:
                    self._status = _MID_INIT
                return
        currents = list(self.delivered_mA(t_s))
        currents[ch - 1] = c.current_mA
        c.next_s = t_s + c.period_s
        self._pulse(t_s, currents)

    def _tick(self, now_s: float) -> None:
        if self._status not in (_MID_INIT, _MID_RUNNING):
            return
        deadline = self._last_valid_s + self.watchdog_s
        limit = min(now_s, deadline)
        while self._channels:
            ch = min(self._channels, key=lambda k: self._channels[k].next_s)
            if self._channels[ch].next_s > limit:
                break
            self._pulse_channel(ch, self._channels[ch].next_s)
        if now_s >= deadline:
            if self.stimulating:  # a trip that stopped stimulation (not one after a session ended)
                self._watchdog_stops += 1
            self._stop_all(deadline)
            self._status = _NONE
            self._watchdog_tripped = True
            self._watchdog_trips += 1

    def _next_deadline(self, now_s: float) -> float:
        if self._status not in (_MID_INIT, _MID_RUNNING):
            return math.inf
        nxt = min((c.next_s for c in self._channels.values()), default=math.inf)
        return min(nxt, self._last_valid_s + self.watchdog_s)
