"""The safety supervisor between the controller and the stimulator (on in every mode).

Every sample it checks the sensor reading (missing/stale, NaN, a jump larger than the leg can move in one
sample, the angle outside the safe range) and the controller's command (exception, NaN, outside [0, 1],
repeated overruns), limits the command to the participant's hard current limit and its rise to a slew rate,
and decides what is applied. Every intervention is an :class:`Event` with its reason.

Policy (documented choices):
- a bad reading turns stimulation off for that sample; control resumes only after ``recovery_samples``
  consecutive good readings; ``abort_after`` consecutive bad readings stop the session;
- outside the safe angle range stimulation is off (the leg falls back toward rest, inside the range);
- a controller failure switches, for the rest of the session, to the fallback controller if one is given,
  otherwise it stops the session; either way the sample that failed gets no stimulation;
- the slew limit applies to increases only: stimulation can always drop at once. A run of samples limited
  by it is one ``slew_limit`` event (at its first sample), so a long ramp is not a thousand events.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from ..defaults import DT_S
from ..errors import InputError
from ..plant import Reading

__all__ = ["SupervisorConfig", "Supervisor", "Event", "SessionAbort", "RigFault"]


class SessionAbort(RuntimeError):
    """The supervisor stopped the session (stimulation is off); the message says why."""


class RigFault(SessionAbort):
    """The rig reported a fault (a stimulator's error, a port that failed): the session stops at once and the
    fault is an event of kind ``kind`` in the log.

    Parameters
    ----------
    kind : str
        Event kind (e.g. ``"device_electrode"``, ``"device_no_ack"``).
    detail : str
        What happened, naming the device and channel.
    """

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(detail)
        self.kind = kind
        self.detail = detail


@dataclass(frozen=True)
class SupervisorConfig:
    """Limits enforced on every sample.

    Attributes
    ----------
    u_max : float
        Largest normalised stimulation allowed: the participant's hard current limit [-].
    max_rise_per_s : float
        Slew-rate limit on increases of the normalised stimulation [1/s] (50/s: 0 to 1 in 20 ms).
    angle_min_deg, angle_max_deg : float
        Safe range of the knee angle [deg]; stimulation off outside it.
    max_speed_deg_s : float
        Fastest plausible knee movement [deg/s]: a reading that jumped further in one sample is a fault.
    recovery_samples : int
        Good readings needed after a sensor fault before the controller drives the stimulator again.
    abort_after : int
        Consecutive bad readings after which the session stops.
    """

    u_max: float = 1.0
    max_rise_per_s: float = 50.0
    angle_min_deg: float = 2.0
    angle_max_deg: float = 115.0
    max_speed_deg_s: float = 900.0
    recovery_samples: int = 5
    abort_after: int = 50

    def __post_init__(self) -> None:
        if not 0.0 < self.u_max <= 1.0:
            raise InputError(f"`u_max` must be in (0, 1], got {self.u_max!r}")
        if not self.max_rise_per_s > 0:
            raise InputError(f"`max_rise_per_s` must be > 0 1/s, got {self.max_rise_per_s!r}")
        if not -10.0 <= self.angle_min_deg < self.angle_max_deg <= 180.0:
            raise InputError(
                "safe angle range must satisfy -10 <= min < max <= 180 deg, got "
                f"[{self.angle_min_deg}, {self.angle_max_deg}]"
            )
        if not self.max_speed_deg_s > 0:
            raise InputError(f"`max_speed_deg_s` must be > 0, got {self.max_speed_deg_s!r}")
        if self.recovery_samples < 0 or self.abort_after < 1:
            raise InputError("`recovery_samples` must be >= 0 and `abort_after` >= 1")


@dataclass
class Event:
    """An intervention or incident: sample ``k``, time ``t`` [s], ``kind``, human-readable ``detail``."""

    k: int
    t: float
    kind: str
    detail: str

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return {"k": self.k, "t": self.t, "kind": self.kind, "detail": self.detail}


@dataclass
class Supervisor:
    """Checks readings and commands and returns the stimulation actually applied.

    Parameters
    ----------
    config : SupervisorConfig
        Limits.
    dt : float
        Sampling period [s] (for the slew and jump limits).
    events : list of Event
        Interventions so far (cleared by :meth:`reset`).
    """

    config: SupervisorConfig = field(default_factory=SupervisorConfig)
    dt: float = DT_S
    events: list[Event] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Start a new session: no events, no faults, stimulation off."""
        self.events = []
        self.last_u = 0.0
        self.bad_in_a_row = 0
        self.good_in_a_row = self.config.recovery_samples
        self.last_angle = math.nan
        self.last_seq: int | None = None
        self.failed = False
        self.using_fallback = False
        self._out_of_range = False
        self._slewing = False  # the previous sample was slew-limited
        self._slew_limited = False  # this sample was
        self._last_k = -1

    def event(self, k: int, t: float, kind: str, detail: str) -> None:
        """Record an event."""
        self.events.append(Event(k, t, kind, detail))

    # ------------------------------------------------------------------ sensors
    def check_reading(self, r: Reading, k: int, t: float) -> bool:
        """Whether the reading may be used for control; records the fault otherwise. Raises
        :class:`SessionAbort` after ``abort_after`` bad readings in a row."""
        c = self.config
        problem = None
        if not r.fresh:
            problem = ("sensor_stale", "no new sample from the rig (missing or stale reading)")
        elif self.last_seq is not None and r.seq >= 0 and r.seq <= self.last_seq:
            problem = ("sensor_frozen", f"sample number did not advance ({r.seq} after {self.last_seq})")
        elif not math.isfinite(r.angle_rad):
            problem = ("sensor_invalid", f"angle reading is {r.angle_rad!r}")
        elif math.isfinite(self.last_angle):
            jump = abs(math.degrees(r.angle_rad - self.last_angle))
            if jump > c.max_speed_deg_s * self.dt * max(1, k - self._last_k):
                problem = (
                    "sensor_implausible",
                    f"angle jumped {jump:.1f} deg in one sample (limit {c.max_speed_deg_s * self.dt:.1f} deg)",
                )
        if problem is None:
            self.last_angle = r.angle_rad
            self._last_k = k
            if r.seq >= 0:
                self.last_seq = r.seq
            self.bad_in_a_row = 0
            self.good_in_a_row += 1
            deg = math.degrees(r.angle_rad)
            out = not c.angle_min_deg <= deg <= c.angle_max_deg
            if out and not self._out_of_range:
                self.event(
                    k,
                    t,
                    "angle_guard",
                    f"angle {deg:.1f} deg outside the safe range "
                    f"[{c.angle_min_deg}, {c.angle_max_deg}] deg; stimulation off",
                )
            elif not out and self._out_of_range:
                self.event(k, t, "angle_guard_cleared", f"angle {deg:.1f} deg back in the safe range")
            self._out_of_range = out
            return True
        if self.bad_in_a_row == 0:
            self.event(k, t, problem[0], problem[1] + "; stimulation off")
        self.bad_in_a_row += 1
        self.good_in_a_row = 0
        if r.seq >= 0 and problem[0] != "sensor_frozen":
            self.last_seq = max(self.last_seq or r.seq, r.seq)
        if self.bad_in_a_row >= c.abort_after:
            self.event(k, t, "abort", f"{self.bad_in_a_row} bad readings in a row; session stopped")
            raise SessionAbort(f"{self.bad_in_a_row} bad sensor readings in a row ({problem[1]})")
        return False

    def may_control(self) -> bool:
        """Whether the controller may drive the stimulator this sample (good, recovered sensor, angle in range)."""
        return self.bad_in_a_row == 0 and self.good_in_a_row > self.config.recovery_samples and not self._out_of_range

    # ------------------------------------------------------------------ commands
    def command(self, u_cmd: float, k: int, t: float) -> float | None:
        """The stimulation to apply for command ``u_cmd``, or None if the command is a controller failure
        (non-finite or outside [0, 1]; the caller then calls :meth:`controller_failed`)."""
        if not math.isfinite(u_cmd) or u_cmd < 0.0 or u_cmd > 1.0:
            return None
        u = u_cmd
        c = self.config
        if u > c.u_max:
            self.event(k, t, "current_limit", f"command {u:.4f} limited to the participant's limit {c.u_max:.4f}")
            u = c.u_max
        rise = c.max_rise_per_s * self.dt
        if u > self.last_u + rise:
            if not self._slewing:  # one event per episode: a long ramp is one event, not one per sample
                self.event(
                    k,
                    t,
                    "slew_limit",
                    f"command {u:.4f} rises faster than {c.max_rise_per_s:g}/s; "
                    f"limited to {self.last_u + rise:.4f} (and until the command "
                    "falls within the limit again)",
                )
            self._slew_limited = True
            u = self.last_u + rise
        return u

    def applied(self, u: float) -> float:
        """Record what was sent (for the slew limit) and return it.

        Parameters
        ----------
        u : float
            The normalised stimulation sent this sample [-].
        """
        self.last_u = u
        # a slew-limit episode lasts while consecutive samples are limited; any other sample ends it
        self._slewing, self._slew_limited = self._slew_limited, False
        return u

    def controller_failed(self, k: int, t: float, reason: str, have_fallback: bool) -> None:
        """Handle a controller failure: switch to the fallback (latched) or stop the session."""
        if have_fallback and not self.using_fallback:
            self.using_fallback = True
            self.event(
                k,
                t,
                "controller_failure",
                f"{reason}; stimulation off this sample, switching to the fallback controller",
            )
            return
        self.failed = True
        self.event(k, t, "controller_failure", f"{reason}; stimulation off, session stopped")
        raise SessionAbort(f"controller failure: {reason}")
