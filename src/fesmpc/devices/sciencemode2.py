"""RehaStim 2 (Hasomed) over ScienceMode2: :class:`RehaStim2`, a
:class:`~fesmpc.devices.base.StimulatorProtocol` on an open serial port.

Every number here comes from the public "ScienceMode2 – Description and Protocol" v1.24 (Hasomed,
2012-12-12); the section is named where it is used. The framing, the command numbers and the decoders of the
device's packets are in :mod:`fesmpc.devices.sciencemode2_frames`; the device's limits and the data of the
packets the driver sends in :mod:`fesmpc.devices.sciencemode2_payloads` (both re-exported here).

Safety: every acknowledgement has a deadline (``ack_timeout_s``); the handshake gives up after
:data:`HANDSHAKE_S`; an error acknowledgement, a StimulationError packet, a device reset (an Init packet in a
session) and a port error each raise :class:`~fesmpc.devices.base.DeviceFaultError` at once. A current that is
not a whole number of 2 mA steps, above 126 mA or above the session's limit is refused, never rounded.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from ..errors import InputError
from ..extras import require
from .base import DeviceFault, DeviceFaultError, StimulationSettings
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
from .sciencemode2_payloads import (
    CURRENT_MAX_MA,
    LIMITS,
    _channels,
    _current,
    encode_init_ack,
    encode_init_channel_list_mode,
    encode_single_pulse,
    encode_start_channel_list_mode,
    main_interval_code,
    main_interval_ms,
)

__all__ = [
    "HANDSHAKE_S",
    "RehaStim2",
    # re-exported from sciencemode2_payloads
    "LIMITS",
    "CURRENT_MAX_MA",
    "main_interval_code",
    "main_interval_ms",
    "encode_init_ack",
    "encode_init_channel_list_mode",
    "encode_start_channel_list_mode",
    "encode_single_pulse",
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


#: Longest the handshake waits for the device (an Init, or an answer to GetStimulationMode) [s].
HANDSHAKE_S = 1.5
_POLL_S = 0.0005  # how often a wait looks at the port [s]
_INIT_WAIT_S = 1.0  # the device repeats Init every 500 ms: after this long without one, probe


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
