"""RehaStim 2 (Hasomed) over ScienceMode2: the command set, its payloads, and :class:`RehaStim2`, a
:class:`~fesmpc.devices.base.StimulatorProtocol` on an open serial port.

Every number here comes from the public "ScienceMode2 – Description and Protocol" v1.24 (Hasomed,
2012-12-12); the section is named where it is used. The framing, the command numbers and the decoders of the
device's packets are in :mod:`fesmpc.devices.sciencemode2_frames` (re-exported here).

Safety: every acknowledgement has a deadline (``ack_timeout_s``); the handshake gives up after
:data:`HANDSHAKE_S`; an error acknowledgement, a StimulationError packet, a device reset (an Init packet in a
session) and a port error each raise :class:`~fesmpc.devices.base.DeviceFaultError` at once. A current that is
not a whole number of 2 mA steps, above 126 mA or above the session's limit is refused, never rounded.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

from ..errors import InputError
from ..extras import require
from .base import DeviceFault, DeviceFaultError, DeviceLimits, StimulationSettings
from .sciencemode2_frames import (
    ACK_RESULTS,
    ESCAPE,
    KEY,
    MAX_DATA_BYTES,
    START,
    STIMULATION_ERRORS,
    STOP,
    Command,
    FrameDecoder,
    Packet,
    ScienceMode2Error,
    StimulationMode,
    ack_result,
    crc8,
    decode_frame,
    decode_stimulation_error,
    decode_stimulation_mode,
    describe_result,
    encode_frame,
    stuff,
    unstuff,
)

__all__ = [
    "LIMITS",
    "CURRENT_MAX_MA",
    "HANDSHAKE_S",
    "main_interval_code",
    "main_interval_ms",
    "encode_init_ack",
    "encode_init_channel_list_mode",
    "encode_start_channel_list_mode",
    "encode_single_pulse",
    "RehaStim2",
    # re-exported from sciencemode2_frames
    "Command",
    "StimulationMode",
    "ACK_RESULTS",
    "STIMULATION_ERRORS",
    "ack_result",
    "describe_result",
    "decode_stimulation_mode",
    "decode_stimulation_error",
    "START",
    "STOP",
    "ESCAPE",
    "KEY",
    "MAX_DATA_BYTES",
    "ScienceMode2Error",
    "Packet",
    "crc8",
    "stuff",
    "unstuff",
    "encode_frame",
    "decode_frame",
    "FrameDecoder",
]


#: What the RehaStim 2 can do (section 4.3): 8 channels, given in increasing order; pulse width 20-500 us in
#: whole microseconds; main interval 8-1025 ms (so 0.98-125 Hz); 0-126 mA in 2 mA steps (the protocol's byte
#: allows 130, the device delivers up to 126). The rig file checks its ``[stimulator]`` table with it.
LIMITS = DeviceLimits(
    name="RehaStim 2",
    pulse_width_us=(20.0, 500.0),
    pulse_width_step_us=1.0,
    frequency_hz=(1000.0 / 1025.0, 125.0),
    current_max_mA=126.0,
    current_step_mA=2.0,
    channels=(1, 8),
    channels_increasing=True,
)
#: Highest current sent [mA].
CURRENT_MAX_MA = LIMITS.current_max_mA
#: Longest the handshake waits for the device (an Init, or an answer to GetStimulationMode) [s].
HANDSHAKE_S = 1.5
_POLL_S = 0.0005  # how often a wait looks at the port [s]
_INIT_WAIT_S = 1.0  # the device repeats Init every 500 ms: after this long without one, probe
_CHANNELS = range(1, 9)
_MAIN_CODE = (14, 2048)  # main stimulation interval = code * 0.5 ms + 1 ms, at least 8 ms (section 4.3)
_INTER_PULSE_CODE = (13, 255)  # inter pulse interval = code * 0.5 ms + 1.5 ms, at least 8 ms (section 4.3)


def _port_errors() -> tuple[type[BaseException], ...]:
    """What a serial port raises when it fails: pyserial's SerialException is an OSError; termios.error (a
    reconfiguration failing) is not; ValueError/TypeError come from a closed or vanished handle."""
    errors: list[type[BaseException]] = [OSError, ValueError, TypeError]
    try:
        import termios

        errors.append(termios.error)
    except ImportError:  # not on Windows
        pass
    return tuple(errors)


_PORT_ERRORS = _port_errors()


def main_interval_code(period_ms: float) -> int:
    """The InitChannelListMode code of a main stimulation interval, rounded to the device's 0.5 ms steps
    (interval = code * 0.5 ms + 1 ms; section 4.3).

    Parameters
    ----------
    period_ms : float
        Main stimulation interval [ms], in [8, 1025] (8 ms: the document's minimum for the current firmware).

    Returns
    -------
    int
        The code, in [14, 2048].
    """
    code = round((period_ms - 1.0) / 0.5) if math.isfinite(period_ms) else -1
    if not _MAIN_CODE[0] <= code <= _MAIN_CODE[1]:
        raise InputError(
            f"RehaStim 2: main stimulation interval must be in [8, 1025] ms (frequency "
            f"[0.976, 125] Hz), got {period_ms!r} ms"
        )
    return code


def main_interval_ms(code: int) -> float:
    """The main stimulation interval a code stands for [ms] (inverse of :func:`main_interval_code`).

    Parameters
    ----------
    code : int
        InitChannelListMode main-interval code [0, 2048].

    Returns
    -------
    float
        ``code * 0.5 + 1`` [ms].
    """
    return code * 0.5 + 1.0


def _channels(channels: Sequence[int], field: str) -> tuple[int, ...]:
    chans = tuple(channels)
    for c in chans:
        if isinstance(c, bool) or not isinstance(c, int) or c not in _CHANNELS:
            raise InputError(f"RehaStim 2: {field} must be channel numbers in [1, 8], got {c!r}")
    if len(set(chans)) != len(chans):
        raise InputError(f"RehaStim 2: {field} must not repeat a channel, got {chans}")
    return tuple(sorted(chans))


def _mask(channels: Sequence[int]) -> int:
    return sum(1 << (c - 1) for c in channels)


def _pulse_width(pulse_width_us: float) -> int:
    pw = float(pulse_width_us)
    lo, hi = (int(v) for v in LIMITS.pulse_width_us)
    if not (math.isfinite(pw) and lo <= pw <= hi and pw == round(pw)):
        raise InputError(
            f"RehaStim 2: pulse_width_us must be a whole number of microseconds in [{lo}, {hi}] "
            f"us, got {pulse_width_us!r}"
        )
    return int(pw)


def _current(current_mA: float, field: str, limit_mA: float = CURRENT_MAX_MA) -> int:
    cur = float(current_mA)
    cap = min(CURRENT_MAX_MA, limit_mA)
    steps = cur / 2.0
    if not (math.isfinite(cur) and 0.0 <= cur <= cap and abs(steps - round(steps)) < 1e-9):
        raise InputError(f"RehaStim 2: {field} must be a multiple of 2 mA in [0, {cap:g}] mA, got {current_mA!r}")
    return round(cur)


def encode_init_ack(result: int = 0) -> bytes:
    """Data of an InitAck (section 4.1): the result byte.

    Parameters
    ----------
    result : int
        0: version accepted, connection established; -5: incompatible version.

    Returns
    -------
    bytes
        One byte.
    """
    if result not in (0, -5):
        raise InputError(f"RehaStim 2: InitAck result must be 0 or -5, got {result!r}")
    return bytes((result & 0xFF,))


def encode_init_channel_list_mode(
    channels: Sequence[int], period_ms: float, *, inter_pulse_interval_ms: float = 8.0
) -> bytes:
    """Data of an InitChannelListMode (section 4.3), continuous mode, single pulses, no low-frequency
    channels, fixed 1.5 ms channel slots.

    Layout: low-frequency factor (0) | active channels (bit 0 = channel 1) | low-frequency channels (0) |
    inter-pulse-interval code | main-interval code MSB | main-interval code LSB | channel execution (0).

    Parameters
    ----------
    channels : sequence of int
        Active channels [1, 8] (each once).
    period_ms : float
        Main stimulation interval [ms], [8, 1025], rounded to 0.5 ms (see :func:`main_interval_code`).
    inter_pulse_interval_ms : float
        Interval inside a doublet or triplet [ms], [8, 129] in 0.5 ms steps and not above the main interval
        (unused with single pulses; the document's minimum is 8 ms).

    Returns
    -------
    bytes
        Seven bytes.
    """
    chans = _channels(channels, "channels")
    if not chans:
        raise InputError("RehaStim 2: channels must name at least one channel in [1, 8], got none")
    code = main_interval_code(period_ms)
    ipi = round((inter_pulse_interval_ms - 1.5) / 0.5) if math.isfinite(inter_pulse_interval_ms) else -1
    if not (_INTER_PULSE_CODE[0] <= ipi <= _INTER_PULSE_CODE[1] and ipi * 0.5 + 1.5 <= main_interval_ms(code)):
        raise InputError(
            f"RehaStim 2: inter_pulse_interval_ms must be in [8, 129] ms and not above the main "
            f"interval {main_interval_ms(code):g} ms, got {inter_pulse_interval_ms!r}"
        )
    return bytes((0, _mask(chans), 0, ipi, code >> 8, code & 0xFF, 0))


def encode_start_channel_list_mode(pulse_width_us: float, currents_mA: Sequence[float]) -> bytes:
    """Data of a StartChannelListMode (start and update, section 4.3): for each active channel in increasing
    order, mode (0 = single pulse) | pulse width MSB | pulse width LSB | current.

    Parameters
    ----------
    pulse_width_us : float
        Pulse width of every channel [us], a whole number in [20, 500].
    currents_mA : sequence of float
        Current of each active channel, in increasing channel order [mA], multiples of 2 in [0, 126].

    Returns
    -------
    bytes
        Four bytes per channel.
    """
    pw = _pulse_width(pulse_width_us)
    currents = tuple(currents_mA)
    if not 1 <= len(currents) <= 8:
        raise InputError(f"RehaStim 2: currents_mA must have 1 to 8 entries, got {len(currents)}")
    out = bytearray()
    for k, cur in enumerate(currents):
        out += bytes((0, pw >> 8, pw & 0xFF, _current(cur, f"currents_mA[{k}]")))
    return bytes(out)


def encode_single_pulse(channel: int, pulse_width_us: float, current_mA: float) -> bytes:
    """Data of a SinglePulse (section 4.3): channel (0-based on the wire) | pulse width MSB | LSB | current.

    Parameters
    ----------
    channel : int
        Channel [1, 8] (as printed on the device; sent as ``channel - 1``).
    pulse_width_us : float
        Pulse width [us], a whole number in [20, 500].
    current_mA : float
        Current [mA], a multiple of 2 in [0, 126].

    Returns
    -------
    bytes
        Four bytes.
    """
    (chan,) = _channels((channel,), "channel")
    pw = _pulse_width(pulse_width_us)
    return bytes((chan - 1, pw >> 8, pw & 0xFF, _current(current_mA, "current_mA")))


class RehaStim2:
    """A RehaStim 2 on a serial port: :class:`~fesmpc.devices.base.StimulatorProtocol` over ScienceMode2.

    Use from one thread only (:class:`~fesmpc.devices.stimulator_io.StimulatorIO`); it creates none. Each
    method blocks at most ``ack_timeout_s`` per acknowledgement (:meth:`initialise` at most
    :data:`HANDSHAKE_S` plus four acknowledgements) and raises
    :class:`~fesmpc.devices.base.DeviceFaultError` on any fault.

    Parameters
    ----------
    port : str or serial.Serial
        An open port (anything with ``read``, ``write``, ``in_waiting``, ``reset_input_buffer``, ``close``,
        ``timeout``), or a path or pyserial URL, opened at the first I/O (in :meth:`initialise`) at 460800 Bd,
        8E1, no flow control (section 2.1), with a write timeout of ``ack_timeout_s``.
    ack_timeout_s : float
        Deadline of every acknowledgement [s], in (0, 1] (the device answers within 100 ms, section 2.3).
    clock : callable
        Monotonic clock [s] (for tests).

    Attributes
    ----------
    period_s : float
        The stimulation period in force [s] (NaN before :meth:`initialise`).
    last_sent_times : dict
        Command -> when it was last sent (``clock``) [s].
    sent : collections.deque
        The last 64 packets sent, as ``(t_s, Packet)``.
    stale_acks : int
        Acknowledgements whose packet number was not the one awaited (ignored).
    unexpected : int
        Other packets ignored (e.g. MOTOmed packets).
    device_version : int or None
        Protocol version in the device's last Init.
    decoder : FrameDecoder
        The stream decoder (its ``errors`` count what was dropped).
    """

    name = "RehaStim 2"
    current_step_mA = LIMITS.current_step_mA
    #: What the device can do.
    limits = LIMITS
    watchdog_s = 1.2

    def __init__(self, port: Any, *, ack_timeout_s: float = 0.1, clock: Callable[[], float] = time.monotonic) -> None:
        if not (isinstance(ack_timeout_s, (int, float)) and 0.0 < ack_timeout_s <= 1.0):
            raise InputError(f"RehaStim 2: ack_timeout_s must be in (0, 1] s, got {ack_timeout_s!r}")
        self.ack_timeout_s = float(ack_timeout_s)
        self._clock = clock
        self._url = port if isinstance(port, str) else None
        self._port: Any = None if isinstance(port, str) else port  # a path or URL opens at the first I/O
        # pyserial opens it: missing, that is said now, not from the I/O thread as a device fault
        self._serial = require("serial", "hardware", "the RehaStim 2 driver") if self._url is not None else None
        self.port_name = port if isinstance(port, str) else str(getattr(port, "port", None) or port)
        self._closed = False
        self._number = 0
        self._connected = False
        self._settings: StimulationSettings | None = None
        self._channels: tuple[int, ...] = ()
        self._pending: deque[Packet] = deque()
        self.decoder = FrameDecoder()
        self.period_s = math.nan
        self.last_sent_times: dict[Command, float] = {}
        self.last_write_s = math.nan
        self.sent: deque[tuple[float, Packet]] = deque(maxlen=64)
        self.stale_acks = 0
        self.unexpected = 0
        self.device_version: int | None = None

    def _open(self, url: str) -> Any:
        assert self._serial is not None  # required in __init__ for a port given by name
        try:
            return self._serial.serial_for_url(
                url, baudrate=460800, bytesize=8, parity="E", stopbits=1, timeout=0, write_timeout=self.ack_timeout_s
            )
        except _PORT_ERRORS as exc:
            raise self._fault("port", f"RehaStim 2: cannot open {url}: {exc}") from exc

    # -- faults, port I/O ----------------------------------------------------------------------------------
    def _fault(self, kind: str, detail: str, channel: int | None = None) -> DeviceFaultError:
        return DeviceFaultError(DeviceFault(kind, detail, channel, self._clock()))

    def _io(self, what: str, fn: Callable[[], Any]) -> Any:
        if self._closed:
            raise self._fault("port", f"RehaStim 2 on {self.port_name}: port is closed ({what})")
        if self._port is None and self._url is not None:
            self._port = self._open(self._url)
        try:
            return fn()
        except _PORT_ERRORS as exc:
            raise self._fault("port", f"RehaStim 2 on {self.port_name}: {what} failed: {exc}") from exc

    def _checked(self, decode: Callable[[Packet], Any], packet: Packet) -> Any:
        try:
            return decode(packet)
        except ScienceMode2Error as exc:
            raise self._fault("protocol", f"RehaStim 2 on {self.port_name}: {exc}") from exc

    def _send(self, command: Command, data: bytes = b"", number: int | None = None) -> int:
        if number is None:
            number, self._number = self._number, (self._number + 1) & 0xFF
        frame = encode_frame(number, int(command), data)
        self._io(f"writing {command.name}", lambda: self._port.write(frame))
        t = self._clock()
        self.last_write_s = t
        self.last_sent_times[command] = t
        self.sent.append((t, Packet(number, int(command), bytes(data))))
        return number

    def _read(self, wait_s: float) -> None:
        """Read what is waiting (never more, so never blocking); if nothing is, look again every
        :data:`_POLL_S` for up to ``wait_s`` [s]. The port's own timeout is left alone."""
        deadline = self._clock() + wait_s
        while True:
            n = self._io("reading", lambda: self._port.in_waiting)
            if n:
                chunk = self._io("reading", lambda: self._port.read(n))  # noqa: B023 (called at once)
                self._pending.extend(self.decoder.feed(chunk))
                return
            left = deadline - self._clock()
            if left <= 0.0:
                return
            time.sleep(min(_POLL_S, left))

    # -- packets -------------------------------------------------------------------------------------------
    def _unsolicited(self, packet: Packet) -> None:
        """Raise on a StimulationError or (in a session) an Init; count the other packets."""
        if packet.command == Command.StimulationError:
            kind, text = decode_stimulation_error(packet) if packet.data else ("module", "stimulation error")
            self._settings = None  # the device has stopped and is back in start mode (section 1.3)
            chans = self._channels
            where = f" on channel{'s' if len(chans) > 1 else ''} {', '.join(map(str, chans))}" if chans else ""
            raise self._fault(kind, f"RehaStim 2: {text}{where}", chans[0] if len(chans) == 1 else None)
        if packet.command == Command.Init:
            self.device_version = packet.data[0] if packet.data else None
            if self._connected:
                self._connected = False  # a later initialise answers the next Init
                self._settings = None
                raise self._fault("module", "RehaStim 2 reset itself (watchdog or power)")
        elif packet.command % 2 == 1:  # an acknowledgement (or UnknownCommand) of another packet number
            self.stale_acks += 1
        else:
            self.unexpected += 1

    def _await(self, number: int, command: Command, check: bool = True) -> int:
        """The result of the acknowledgement of ``command`` sent as ``number``, within ``ack_timeout_s``
        (raises on a non-zero result if ``check``)."""
        return self._await_ack(number, command, check)[0]

    def _await_ack(self, number: int, command: Command, check: bool = True) -> tuple[int, Packet]:
        """The result and the packet of the acknowledgement of ``command`` sent as ``number``."""
        expected = {int(command) + 1, int(Command.UnknownCommand)}
        deadline = self._clock() + self.ack_timeout_s
        while True:
            while self._pending:
                packet = self._pending.popleft()
                if packet.command in expected and packet.number == number:
                    if packet.command == Command.UnknownCommand:
                        raise self._fault("error_ack", f"RehaStim 2 does not know {command.name}")
                    result = self._checked(ack_result, packet)
                    if result != 0 and check:
                        raise self._fault("error_ack", f"RehaStim 2 refused {command.name}: {describe_result(result)}")
                    return result, packet
                self._unsolicited(packet)
            remaining = deadline - self._clock()
            if remaining <= 0.0:
                raise self._fault(
                    "no_ack",
                    f"RehaStim 2 on {self.port_name} did not acknowledge {command.name} "
                    f"within {self.ack_timeout_s * 1e3:.0f} ms",
                )
            self._read(min(remaining, 0.02))

    def _command(self, command: Command, data: bytes = b"", check: bool = True) -> int:
        return self._await(self._send(command, data), command, check)

    # -- handshake -----------------------------------------------------------------------------------------
    def _handshake(self) -> StimulationMode:
        """Answer the device's Init, or (if it sends none: already connected) ask its mode; section 3.5."""
        t0 = self._clock()
        if not self._connected:
            self._pending.clear()
            self._io("clearing the input", lambda: self._port.reset_input_buffer())
            self.decoder.reset()
        probe_at = t0 if self._connected else t0 + _INIT_WAIT_S
        probe: int | None = None
        heard, errors0 = False, self.decoder.errors
        while True:
            while self._pending:
                packet = self._pending.popleft()
                heard = True
                if packet.command == Command.Init:
                    self.device_version = packet.data[0] if packet.data else None
                    self._send(Command.InitAck, encode_init_ack(0), number=packet.number)
                    self._connected = True
                    return StimulationMode.Start
                if packet.command == Command.GetStimulationModeAck and packet.number == probe:
                    _, mode = self._checked(decode_stimulation_mode, packet)
                    if mode is not None:
                        self._connected = True
                        return mode
                    probe, probe_at = None, self._clock() + 0.02  # transfer error or busy: ask again
                    continue
                self._unsolicited(packet)
            now = self._clock()
            if now - t0 >= HANDSHAKE_S:
                self._connected = False
                what = (
                    "sent nothing"
                    if not heard and self.decoder.errors == errors0
                    else "sent no Init and did not answer GetStimulationMode"
                )
                raise self._fault(
                    "no_ack",
                    f"RehaStim 2 on {self.port_name} {what} within {HANDSHAKE_S:g} s (unplugged or switched off?)",
                )
            if probe is None and now >= probe_at:
                probe = self._send(Command.GetStimulationMode)
            next_event = t0 + HANDSHAKE_S if probe is not None else probe_at
            self._read(max(0.0005, min(next_event - now, 0.05)))

    # -- StimulatorProtocol --------------------------------------------------------------------------------
    def initialise(self, settings: StimulationSettings) -> float:
        """Connect (answer Init, or find the device already connected), configure the channel list and start
        it with zero current.

        Parameters
        ----------
        settings : StimulationSettings
            Channels [1, 8], pulse width [us] (whole, [20, 500]), frequency [Hz] (main interval [8, 1025] ms),
            current limit [mA] ([0, 126]).

        Returns
        -------
        float
            The stimulation period in force [s] (``1 / frequency_hz`` rounded to the device's 0.5 ms).
        """
        LIMITS.check(settings)  # the rig file's check, before the port is touched
        chans = _channels(settings.channels, "channels")
        code = main_interval_code(1000.0 / float(settings.frequency_hz))
        init_data = encode_init_channel_list_mode(chans, main_interval_ms(code))
        start_data = encode_start_channel_list_mode(settings.pulse_width_us, (0.0,) * len(chans))

        self._settings, self._channels = None, chans
        self.period_s = math.nan
        mode = self._handshake()
        if mode != StimulationMode.Start:  # left running or initialised: InitChannelListMode needs start mode
            self._command(Command.StopChannelListMode)
        self._command(Command.InitChannelListMode, init_data)
        self._command(Command.StartChannelListMode, start_data)
        self._settings = settings
        self.period_s = main_interval_ms(code) / 1000.0
        return self.period_s

    def update(self, currents_mA: tuple[float, ...]) -> None:
        """Set the current of each configured channel (StartChannelListMode) and wait for its acknowledgement.

        Parameters
        ----------
        currents_mA : tuple of float
            One current per configured channel, in the order of ``settings.channels`` [mA]: multiples of 2, in
            [0, min(126, current_limit_mA)]; anything else is refused (InputError), never rounded.
        """
        settings = self._settings
        if settings is None:
            raise ScienceMode2Error("RehaStim 2: update() before initialise() (or after a stop or a fault)")
        currents = tuple(currents_mA)
        if len(currents) != len(settings.channels):
            raise InputError(
                f"RehaStim 2: currents_mA must have {len(settings.channels)} entries (channels "
                f"{settings.channels}), got {len(currents)}"
            )
        for ch, cur in zip(settings.channels, currents, strict=True):
            _current(cur, f"currents_mA (channel {ch})", float(settings.current_limit_mA))
        self.poll()  # a fault the device already reported stops here, before anything is sent
        self._command(Command.StartChannelListMode, encode_start_channel_list_mode(settings.pulse_width_us, currents))

    def keep_alive(self) -> None:
        """Feed the watchdog with a GetStimulationMode and check its acknowledgement (section 4.2).

        The Watchdog command (section 4.1) would feed it too, but has no acknowledgement: a device that stopped
        answering would go unnoticed while the current does not change. GetStimulationMode is answered, so a
        silent device is a ``no_ack`` fault within ``ack_timeout_s`` of the keep-alive, and a device that is no
        longer stimulating (it reset, or stopped by itself) is a ``module`` fault.
        """
        self.poll()
        _, packet = self._await_ack(self._send(Command.GetStimulationMode), Command.GetStimulationMode)
        _, mode = self._checked(decode_stimulation_mode, packet)
        if self._settings is not None and mode != StimulationMode.Started:
            raise self._fault("module", f"RehaStim 2 is no longer stimulating (mode {mode!r})")

    def poll(self) -> None:
        """Read what the device sent unasked, without waiting; raise on a StimulationError or a reset."""
        self._read(0.0)
        while self._pending:
            self._unsolicited(self._pending.popleft())

    def stop(self) -> None:
        """Stop stimulation (StopChannelListMode) and wait for its acknowledgement; the device is then in start
        mode and :meth:`initialise` must be called before stimulating again.

        If the device answers "transfer error" or "busy" (it is alive, the stop did not take) the stop is sent
        once more; no acknowledgement within ``ack_timeout_s`` raises ``no_ack`` at once.
        """
        self._settings = None
        result = self._command(Command.StopChannelListMode, check=False)
        if result in (-1, -8):
            result = self._command(Command.StopChannelListMode, check=False)
        if result != 0:
            raise self._fault("error_ack", f"RehaStim 2 refused StopChannelListMode: {describe_result(result)}")

    def close(self) -> None:
        """Close the port (idempotent; call :meth:`stop` first)."""
        if self._closed:
            return
        self._closed = True
        self._settings = None
        self._connected = False
        if self._port is None:
            return
        try:
            self._port.close()
        except _PORT_ERRORS as exc:
            raise self._fault("port", f"RehaStim 2 on {self.port_name}: closing failed: {exc}") from exc
