"""An emulated Hasomed RehaStim 2 speaking ScienceMode2 on a pseudo-terminal.

Written from the public protocol description (ScienceMode2, Description and Protocol, v1.24, 2012-12-12) and
``docs/rig.md``; not from any driver. What the device does, as emulated:

* **Framing**: ``F0 | 81 crc^55 | 81 len^55 | stuffed (packet number, command, data) | 0F``; CRC-8
  (polynomial 0x07, initial 0) and length over the stuffed payload; a payload byte F0, 0F or 81 is sent as
  ``81, byte^55``. Two-byte fields are sent most significant byte first, as the description lays them out.
* **Connection**: after power-on (:meth:`start`) and after a watchdog reset the device sends Init
  (``number, 1, version``, its own packet counter) every 500 ms until the PC answers InitAck (``echoed number,
  2, 0``); until then it ignores every command.
* **Modes**: start mode --InitChannelListMode--> initialised --StartChannelListMode--> started (the same
  command updates); StopChannelListMode returns to start mode from any mode. InitChannelListMode is accepted
  only in start mode, StartChannelListMode only when initialised or started, SinglePulse only in start mode;
  otherwise the answer is "wrong mode" (-3). Parameters out of range, or too many or too few, give
  "parameter error" (-2). Each command is answered (``command + 1``, the PC's packet number echoed, a result
  byte) about ``ack_delay_s`` after it arrived; a frame with a wrong checksum or length is answered with
  "transfer error" (-1); an unknown command with UnknownCommand (3, echoing the command byte). The Watchdog
  command (4) is not answered.
* **Pulses**: while stimulating, the channel list is processed every main stimulation interval; the current of
  each channel changes only at those pulses (an update applies at the next one), rounded down to
  ``current_step_mA``. :meth:`delivered_mA` and ``on_pulse`` show it.
* **Watchdog**: no valid packet for ``watchdog_s`` (1.2 s) while connected stops all stimulation, resets every
  mode and the connection; the device then sends Init again every 500 ms.

Fault kinds (:meth:`inject`, or ``faults=`` at construction) and what each does on the wire:

``no_ack``
    The device goes on acting on commands (and its watchdog is fed) but sends nothing at all: no answers, no
    Init, no StimulationError. Until cleared (or ``count`` answers).
``error_ack``
    The next command that has an answer (``count`` of them) is refused: not acted on, answered with result
    ``code`` (default -1, transfer error; e.g. -2 parameter, -3 wrong mode, -8 busy).
``late_ack``
    The next answer (``count`` of them) is sent ``delay_s`` late (default 0.3 s); the command itself takes
    effect at once.
``electrode``, ``emergency_switch``, ``module``
    At the first pulse at or after the fault's time while stimulating, the device sends StimulationError
    (``own number, 38, code``: -2, -1, -3), stops stimulating (no pulse from then on) and returns to start
    mode, as the description says the device does.
``silent``
    As if unplugged: the device acts on nothing it receives (the frames are still recorded, flagged
    ``ignored``) and sends nothing; its watchdog therefore trips after 1.2 s and stops stimulation.
``garbled``
    Before the next packet the device sends (``count`` of them), it sends 3-12 bytes of line noise (never F0
    or 0F) and a well-framed packet with a wrong checksum.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

from ._framing import (
    ESC,
    KEY,
    START,
    STOP,
    StuffingError,
    crc8,
    stuff,
    stuffed_byte,
    unstuff,
)
from .faults import ANSWER_FAULTS, FaultSpec
from .pty_device import PtyDevice, PulseCallback

__all__ = [
    "SM2_COMMANDS",
    "SM2_FAULTS",
    "RehaStim2Emulator",
    "Sm2Packet",
    "sm2_frame",
]

#: Command numbers of ScienceMode2 (stimulation part).
SM2_COMMANDS: dict[str, int] = {
    "Init": 1,
    "InitAck": 2,
    "UnknownCommand": 3,
    "Watchdog": 4,
    "GetStimulationMode": 10,
    "GetStimulationModeAck": 11,
    "InitChannelListMode": 30,
    "InitChannelListModeAck": 31,
    "StartChannelListMode": 32,
    "StartChannelListModeAck": 33,
    "StopChannelListMode": 34,
    "StopChannelListModeAck": 35,
    "SinglePulse": 36,
    "SinglePulseAck": 37,
    "StimulationError": 38,
}
_C = SM2_COMMANDS

#: Fault kinds the RehaStim 2 emulator shows.
SM2_FAULTS: tuple[str, ...] = ANSWER_FAULTS + ("electrode", "emergency_switch", "module")

#: StimulationError codes.
_STIM_ERROR = {"emergency_switch": -1, "electrode": -2, "module": -3}

_OK, _TRANSFER, _PARAMETER, _WRONG_MODE = 0, -1, -2, -3
_START_MODE, _INITIALISED, _STARTED = 0, 1, 2
_MODE_NAMES = {_START_MODE: "start", _INITIALISED: "initialised", _STARTED: "started"}
_N_CHANNELS = 8


@dataclass(frozen=True)
class Sm2Packet:
    """A ScienceMode2 packet, unstuffed.

    Attributes
    ----------
    number : int
        Packet number (0-255).
    command : int
        Command number (see :data:`SM2_COMMANDS`).
    data : bytes
        Command data.
    """

    number: int
    command: int
    data: bytes


def sm2_frame(number: int, command: int, data: bytes = b"") -> bytes:
    """Build a ScienceMode2 frame.

    Parameters
    ----------
    number : int
        Packet number (0-255).
    command : int
        Command number (0-255).
    data : bytes
        Command data (already encoded; signed result bytes as two's complement).

    Returns
    -------
    bytes
        The frame, from start byte to stop byte.
    """
    payload = stuff(bytes((number & 0xFF, command & 0xFF)) + bytes(data))
    if len(payload) > 255:
        raise ValueError(f"ScienceMode2 payload too long ({len(payload)} bytes stuffed)")
    return bytes((START,)) + stuffed_byte(crc8(payload)) + stuffed_byte(len(payload)) + payload + bytes((STOP,))


def _s8(value: int) -> int:
    return value & 0xFF


class RehaStim2Emulator(PtyDevice[Sm2Packet]):
    """An emulated RehaStim 2 (ScienceMode2) on a pseudo-terminal; see the module docstring for what it does
    and for the fault kinds.

    Parameters
    ----------
    on_pulse : callable or None
        Called as ``on_pulse(t_s, currents_mA)`` at each pulse period while stimulating (monotonic time of the
        pulse [s]; current per channel from then on, channel 1 first [mA]), from the device thread.
    faults : sequence of FaultSpec
        Faults to arm at :meth:`start` (``after_s`` counts from it).
    watchdog_s : float
        Longest time without a valid packet before the device stops and resets [s] (device: 1.2).
    init_interval_s : float
        Repetition of Init until answered [s] (device: 0.5).
    first_init_s : float
        Time from :meth:`start` to the first Init [s] (e.g. 0.05 to let a test open the port first: pyserial
        flushes the input when it opens it).
    ack_delay_s : float
        Time from a command to its answer [s] (device: under 20 ms on average).
    start_latency_s : float
        Time from an accepted first StartChannelListMode to the first pulse [s] (device: 10-24 ms).
    protocol_version : int
        Version byte sent in Init (not given by the protocol description; 1 by default).
    current_step_mA : float
        Resolution of the delivered current [mA] (device: 2); a command is rounded down to it.
    max_current_mA : float
        Largest current accepted [mA] (protocol description: 130); above it: parameter error.
    seed : int
        Seed of the line noise of the ``garbled`` fault.
    """

    name = "RehaStim 2"

    def __init__(
        self,
        *,
        on_pulse: PulseCallback | None = None,
        faults: Sequence[FaultSpec] = (),
        watchdog_s: float = 1.2,
        init_interval_s: float = 0.5,
        first_init_s: float = 0.0,
        ack_delay_s: float = 0.002,
        start_latency_s: float = 0.015,
        protocol_version: int = 1,
        current_step_mA: float = 2.0,
        max_current_mA: float = 130.0,
        seed: int = 0,
    ) -> None:
        super().__init__(
            n_channels=_N_CHANNELS,
            ack_delay_s=ack_delay_s,
            on_pulse=on_pulse,
            faults=faults,
            fault_kinds=SM2_FAULTS,
            seed=seed,
        )
        if watchdog_s <= 0 or init_interval_s <= 0 or start_latency_s < 0 or current_step_mA <= 0:
            raise ValueError("watchdog_s, init_interval_s and current_step_mA must be > 0, start_latency_s >= 0")
        self.watchdog_s = watchdog_s
        self.init_interval_s = init_interval_s
        self.first_init_s = first_init_s
        self.start_latency_s = start_latency_s
        self.protocol_version = protocol_version
        self.current_step_mA = current_step_mA
        self.max_current_mA = max_current_mA
        self._connected = False
        self._mode = _START_MODE
        self._counter = 0
        self._init_numbers: deque[int] = deque(maxlen=2)
        self._next_init_s = math.inf
        self._last_valid_s = math.nan
        self._active: tuple[int, ...] = ()
        self._low_freq: frozenset[int] = frozenset()
        self._low_freq_factor = 0
        self._main_interval_s = math.nan
        self._one_shot = False
        self._commanded: dict[int, tuple[int, int, int]] = {}  # channel -> (mode, pulse width [us], current)
        self._stimulating = False
        self._next_pulse_s = math.inf
        self._one_shots: list[float] = []
        self._period = 0
        self._width_us: tuple[int, ...] = (0,) * _N_CHANNELS
        self._watchdog_tripped = False
        self._watchdog_trips = 0
        self._watchdog_stops = 0
        self._stop_acked = False
        self._stim_errors: list[tuple[float, int]] = []
        self._single_pulses: list[tuple[float, int, int, int]] = []
        self._ignored_before_init = 0
        self._inits_sent = 0

    # ----------------------------------------------------------------------------------------- state
    @property
    def connected(self) -> bool:
        """Whether the PC answered Init (commands are acted on only then)."""
        with self._lock:
            return self._connected

    @property
    def mode(self) -> str:
        """Stimulation mode: "start", "initialised" or "started"."""
        with self._lock:
            return _MODE_NAMES[self._mode]

    @property
    def stimulating(self) -> bool:
        """Whether the channel list is being processed (pulses are generated)."""
        with self._lock:
            return self._stimulating

    @property
    def watchdog_tripped(self) -> bool:
        """Whether the device's watchdog ever stopped and reset it since :meth:`start`."""
        with self._lock:
            return self._watchdog_tripped

    @property
    def watchdog_stops(self) -> int:
        """Watchdog trips that stopped stimulation (the controller went quiet mid-session) [-]."""
        with self._lock:
            return self._watchdog_stops

    @property
    def watchdog_trips(self) -> int:
        """How many times the watchdog tripped."""
        with self._lock:
            return self._watchdog_trips

    @property
    def stop_acked(self) -> bool:
        """Whether a StopChannelListMode was acknowledged (sent "ok") since the last start of stimulation."""
        with self._lock:
            return self._stop_acked

    @property
    def stim_errors(self) -> list[tuple[float, int]]:
        """StimulationError packets queued: (time [s], monotonic clock; code)."""
        with self._lock:
            return list(self._stim_errors)

    @property
    def active_channels(self) -> tuple[int, ...]:
        """Channels of the channel list (counting from 1), from the last accepted InitChannelListMode."""
        with self._lock:
            return self._active

    @property
    def main_interval_s(self) -> float:
        """Main stimulation interval in force [s] (NaN before InitChannelListMode; 0 in one-shot mode)."""
        with self._lock:
            return 0.0 if self._one_shot else self._main_interval_s

    @property
    def pulse_width_us(self) -> tuple[int, ...]:
        """Pulse width of each channel's last pulse, channel 1 first [us]."""
        with self._lock:
            return self._width_us

    @property
    def single_pulses(self) -> list[tuple[float, int, int, int]]:
        """SinglePulse commands carried out: (time [s], channel from 1, pulse width [us], current [mA])."""
        with self._lock:
            return list(self._single_pulses)

    @property
    def inits_sent(self) -> int:
        """Init packets queued since :meth:`start`."""
        with self._lock:
            return self._inits_sent

    @property
    def ignored_before_init(self) -> int:
        """Valid packets ignored because the connection was not (or no longer) initialised."""
        with self._lock:
            return self._ignored_before_init

    # ----------------------------------------------------------------------------------------- parsing
    def _parse(self, raw: bytes) -> tuple[Sm2Packet | None, str]:
        if len(raw) < 8:
            return None, "short"
        if raw[1] != ESC or raw[3] != ESC:
            return None, "header"
        crc, length = raw[2] ^ KEY, raw[4] ^ KEY
        body = raw[5:-1]
        try:
            payload = unstuff(body)
        except StuffingError:
            return None, "escape"
        packet = Sm2Packet(payload[0], payload[1], payload[2:]) if len(payload) >= 2 else None
        if packet is None:
            return None, "short"
        if length != len(body):
            return packet, "length"
        if crc8(body) != crc:
            return packet, "crc"
        return packet, ""

    def _bad_frame(self) -> bytes:
        frame = sm2_frame(self._counter, _C["UnknownCommand"], b"\x00")
        wrong = (frame[2] ^ KEY) ^ 0x01  # the right checksum with its lowest bit flipped
        return frame[:1] + stuffed_byte(wrong) + frame[3:]

    # ------------------------------------------------------------------------------------- the commands
    def _answer(self, packet: Sm2Packet, result: int, now_s: float, extra: bytes = b"") -> bool:
        """Queue the acknowledgement of ``packet``; whether it will be sent (no fault suppressed it)."""
        before = self._suppressed
        self._reply(sm2_frame(packet.number, packet.command + 1, bytes((_s8(result),)) + extra), now_s)
        return self._suppressed == before

    def _handle_invalid(self, packet: Sm2Packet | None, error: str, t_s: float) -> None:
        if (
            packet is not None
            and self._connected
            and packet.command
            in (
                _C["GetStimulationMode"],
                _C["InitChannelListMode"],
                _C["StartChannelListMode"],
                _C["StopChannelListMode"],
                _C["SinglePulse"],
            )
        ):
            self._answer(packet, _TRANSFER, t_s)

    def _handle_packet(self, packet: Sm2Packet, t_s: float) -> None:
        cmd = packet.command
        if not self._connected:
            if cmd == _C["InitAck"] and packet.data == b"\x00" and packet.number in self._init_numbers:
                self._connected = True
                self._last_valid_s = t_s
                self._next_init_s = math.inf
            else:
                self._ignored_before_init += 1
            return
        self._last_valid_s = t_s
        if cmd in (_C["Watchdog"], _C["InitAck"]):
            return
        handler = {
            _C["GetStimulationMode"]: self._get_mode,
            _C["InitChannelListMode"]: self._init_clm,
            _C["StartChannelListMode"]: self._start_clm,
            _C["StopChannelListMode"]: self._stop_clm,
            _C["SinglePulse"]: self._single_pulse,
        }.get(cmd)
        if handler is None:
            self._reply(sm2_frame(packet.number, _C["UnknownCommand"], bytes((cmd,))), t_s)
            return
        forced = self._error_code(t_s, _TRANSFER)
        if forced is not None:
            self._answer(packet, forced, t_s)
            return
        handler(packet, t_s)

    def _get_mode(self, packet: Sm2Packet, t_s: float) -> None:
        self._answer(packet, _OK, t_s, bytes((self._mode,)))

    def _init_clm(self, packet: Sm2Packet, t_s: float) -> None:
        if self._mode != _START_MODE:
            self._answer(packet, _WRONG_MODE, t_s)
            return
        d = packet.data
        if len(d) != 7:
            self._answer(packet, _PARAMETER, t_s)
            return
        lff, active, low, _ipi, msb, lsb, execution = d
        main = (msb << 8) | lsb
        main_ms = main * 0.5 + 1.0
        if lff > 7 or active == 0 or main > 2048 or (main and main_ms < 8.0) or execution > 1:
            self._answer(packet, _PARAMETER, t_s)
            return
        self._active = tuple(c + 1 for c in range(_N_CHANNELS) if active >> c & 1)
        self._low_freq = frozenset(c + 1 for c in range(_N_CHANNELS) if low >> c & 1)
        self._low_freq_factor = lff
        self._one_shot = main == 0
        self._main_interval_s = main_ms / 1000.0
        self._commanded = {}
        self._mode = _INITIALISED
        self._answer(packet, _OK, t_s)

    def _start_clm(self, packet: Sm2Packet, t_s: float) -> None:
        if self._mode not in (_INITIALISED, _STARTED):
            self._answer(packet, _WRONG_MODE, t_s)
            return
        d = packet.data
        if len(d) != 4 * len(self._active):
            self._answer(packet, _PARAMETER, t_s)
            return
        commanded = {}
        for i, ch in enumerate(self._active):
            group, pw_msb, pw_lsb, current = d[4 * i : 4 * i + 4]
            width = (pw_msb << 8) | pw_lsb
            if group > 2 or width > 500 or current > self.max_current_mA:
                self._answer(packet, _PARAMETER, t_s)
                return
            commanded[ch] = (group, max(width, 20), current)
        self._commanded = commanded
        if self._mode == _INITIALISED:
            self._mode = _STARTED
            self._stimulating = True
            self._stop_acked = False
            self._period = 0
            if not self._one_shot:
                self._next_pulse_s = t_s + self.start_latency_s
        if self._one_shot:
            self._one_shots.append(t_s + self.start_latency_s)
        self._answer(packet, _OK, t_s)

    def _stop_clm(self, packet: Sm2Packet, t_s: float) -> None:
        self._stop_stimulation(t_s)
        if self._answer(packet, _OK, t_s):
            self._stop_acked = True

    def _single_pulse(self, packet: Sm2Packet, t_s: float) -> None:
        if self._mode != _START_MODE:
            self._answer(packet, _WRONG_MODE, t_s)
            return
        d = packet.data
        if len(d) != 4 or d[0] > 7 or ((d[1] << 8) | d[2]) > 500 or d[3] > self.max_current_mA:
            self._answer(packet, _PARAMETER, t_s)
            return
        self._single_pulses.append((t_s, d[0] + 1, max((d[1] << 8) | d[2], 20), d[3]))
        self._answer(packet, _OK, t_s)

    # ------------------------------------------------------------------------------------ stimulation
    def _stop_stimulation(self, t_s: float) -> None:
        self._stimulating = False
        self._mode = _START_MODE
        self._next_pulse_s = math.inf
        self._one_shots.clear()
        self._set_delivered(t_s, (0.0,) * _N_CHANNELS)

    def _deliver(self, t_s: float) -> None:
        """One pass of the channel list at ``t_s``."""
        for kind in ("electrode", "emergency_switch", "module"):
            if self._faults.take(kind, t_s) is not None:
                self._stim_errors.append((t_s, _STIM_ERROR[kind]))
                self._emit(sm2_frame(self._counter, _C["StimulationError"], bytes((_s8(_STIM_ERROR[kind]),))), t_s)
                self._counter = (self._counter + 1) & 0xFF
                self._stop_stimulation(t_s)
                return
        previous = self.delivered_mA(t_s)
        currents = list(previous)
        widths = list(self._width_us)
        skip = self._low_freq_factor and self._period % (self._low_freq_factor + 1) != 0
        for ch, (_group, width, current) in self._commanded.items():
            if skip and ch in self._low_freq:
                continue
            currents[ch - 1] = math.floor(current / self.current_step_mA + 1e-9) * self.current_step_mA
            widths[ch - 1] = width
        self._width_us = tuple(widths)
        self._period += 1
        self._pulse(t_s, currents)

    # ----------------------------------------------------------------------------------------- timers
    def _on_start(self, now_s: float) -> None:
        self._next_init_s = now_s + self.first_init_s

    def _tick(self, now_s: float) -> None:
        if not self._connected:
            if now_s >= self._next_init_s:
                self._init_numbers.append(self._counter)
                self._emit(sm2_frame(self._counter, _C["Init"], bytes((self.protocol_version & 0xFF,))), now_s)
                self._counter = (self._counter + 1) & 0xFF
                self._inits_sent += 1
                self._next_init_s = max(self._next_init_s + self.init_interval_s, now_s)
            return
        deadline = self._last_valid_s + self.watchdog_s
        while self._stimulating and not self._one_shot and self._next_pulse_s <= min(now_s, deadline):
            self._deliver(self._next_pulse_s)
            self._next_pulse_s += self._main_interval_s
        while self._stimulating and self._one_shots and self._one_shots[0] <= min(now_s, deadline):
            self._deliver(self._one_shots.pop(0))
        if now_s >= deadline:
            if self._stimulating:  # a trip that stopped stimulation (not one after a session ended)
                self._watchdog_stops += 1
            self._stop_stimulation(deadline)
            self._connected = False
            self._watchdog_tripped = True
            self._watchdog_trips += 1
            self._init_numbers.clear()
            self._next_init_s = now_s
            self._tick(now_s)

    def _next_deadline(self, now_s: float) -> float:
        if not self._connected:
            return self._next_init_s
        nxt = min(self._last_valid_s + self.watchdog_s, self._next_pulse_s if self._stimulating else math.inf)
        if self._one_shots:
            nxt = min(nxt, self._one_shots[0])
        return nxt
