"""RehaStim 2 (Hasomed) over ScienceMode2: what the device can do (:data:`LIMITS`) and the data of the
packets the driver sends (InitAck, InitChannelListMode, StartChannelListMode, SinglePulse), with the main
stimulation interval's code.

Every number here comes from the public "ScienceMode2 – Description and Protocol" v1.24 (Hasomed,
2012-12-12), sections 4.1 and 4.3. The framing is :mod:`fesmpc.devices.sciencemode2_frames`; the driver,
:class:`~fesmpc.devices.sciencemode2.RehaStim2`, re-exports these names. A current that is not a whole
number of 2 mA steps or above 126 mA, a pulse width that is not a whole number of microseconds in [20, 500]
and an interval outside the device's range are refused (InputError), never rounded.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from ..errors import InputError
from .base import DeviceLimits

__all__ = [
    "LIMITS",
    "CURRENT_MAX_MA",
    "main_interval_code",
    "main_interval_ms",
    "encode_init_ack",
    "encode_init_channel_list_mode",
    "encode_start_channel_list_mode",
    "encode_single_pulse",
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
_CHANNELS = range(1, 9)
_MAIN_CODE = (14, 2048)  # main stimulation interval = code * 0.5 ms + 1 ms, at least 8 ms (section 4.3)
_INTER_PULSE_CODE = (13, 255)  # inter pulse interval = code * 0.5 ms + 1.5 ms, at least 8 ms (section 4.3)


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
