"""The supervisor's rules for the knee motor of a hybrid machine, applied by the session loop to every command
on a rig with a motor (:func:`fesmpc.runtime.command.supervised_step`): the PC's limits between the
controller's box and the drive's own (``docs/hybrid.md``: limits in three places, so that no single fault can
exceed them).

Every sample :meth:`MotorGuard.command` takes the controller's torque command and returns the torque to send:

- a non-finite command is a controller failure (``None``: the caller stops both actuators for the sample and
  hands over to the fallback or stops the session, as for the stimulation);
- where the stimulation's supervisor does not let the controller act (a bad or unrecovered reading, the
  angle outside the safe range) the torque is 0: zero torque, not holding, lets the shank fall back toward
  hanging, its rest on a leg-extension machine;
- the knee moving faster than ``max_speed_deg_s`` turns the torque off (``motor_speed_guard``) until it is
  slower again: a motor can drive a leg faster than a person should be moved;
- beyond ``tau_max_Nm`` either way the command is limited to it (``motor_limit``);
- a torque moving away from zero rises at most ``max_slew_Nm_per_s`` (``motor_slew``, one event per episode);
  toward zero it may drop at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from ..defaults import DT_S
from ..errors import InputError
from ..model.motor import MotorParams
from .safety import Event

__all__ = ["MotorLimits", "MotorGuard"]


@dataclass(frozen=True)
class MotorLimits:
    """The PC's limits on the knee motor.

    Attributes
    ----------
    tau_max_Nm : float
        Largest torque either way [N m] (at most the motor's bound, the participant file's ``[motor]``).
    max_slew_Nm_per_s : float
        Fastest rise of the torque's magnitude [N m/s] (400: 0 to 40 N m in 0.1 s).
    max_speed_deg_s : float
        Knee speed above which the torque is turned off [deg/s] (a leg-extension exercise moves at tens of
        deg/s; 200 is a fast kick).
    """

    tau_max_Nm: float = 40.0
    max_slew_Nm_per_s: float = 400.0
    max_speed_deg_s: float = 200.0

    def __post_init__(self) -> None:
        for name, lo, hi in (
            ("tau_max_Nm", 0.0, 200.0),
            ("max_slew_Nm_per_s", 0.0, 1e5),
            ("max_speed_deg_s", 0.0, 2000.0),
        ):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and lo < value <= hi):
                raise InputError(f"MotorLimits.{name} must be in ({lo:g}, {hi:g}], got {value!r}")

    @classmethod
    def for_motor(cls, motor: MotorParams, **overrides: float) -> MotorLimits:
        """The default limits with the motor's own torque bound (and any of the fields given).

        Parameters
        ----------
        motor : MotorParams
            The motor.
        **overrides : float
            Fields of :class:`MotorLimits` to set; ``tau_max_Nm`` may not exceed the motor's bound.
        """
        limits = cls(**{"tau_max_Nm": motor.tau_max_Nm, **overrides})
        if limits.tau_max_Nm > motor.tau_max_Nm:
            raise InputError(
                f"MotorLimits.tau_max_Nm ({limits.tau_max_Nm:g} N m) may not exceed the motor's bound "
                f"tau_max_Nm = {motor.tau_max_Nm:g} N m"
            )
        return limits


@dataclass
class MotorGuard:
    """The motor's torque after the PC's limits, with an :class:`~fesmpc.runtime.safety.Event` for every
    intervention.

    Parameters
    ----------
    limits : MotorLimits
        The limits.
    dt : float
        Sample period [s].
    events : list of Event
        Interventions so far (cleared by :meth:`reset`).
    """

    limits: MotorLimits = field(default_factory=MotorLimits)
    dt: float = DT_S
    events: list[Event] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """A new session: no events, torque 0."""
        self.events = []
        self.last_Nm = 0.0
        self._slewing = False
        self._too_fast = False

    def _event(self, k: int, t: float, kind: str, detail: str) -> None:
        self.events.append(Event(k, t, kind, detail))

    def command(self, tau_cmd: float, k: int, t: float, *, may_control: bool, omega_rad_s: float) -> float | None:
        """The torque to send [N m] for the controller's ``tau_cmd`` [N m] at sample ``k`` (time ``t`` [s]), or
        None if the command is a controller failure (not finite). The value returned is remembered for the
        slew limit.

        Parameters
        ----------
        tau_cmd : float
            The controller's torque command [N m] (positive extends the knee).
        k : int
            Sample index.
        t : float
            Time [s].
        may_control : bool
            Whether the stimulation's supervisor lets the controller act this sample.
        omega_rad_s : float
            The knee's estimated angular velocity [rad/s] (NaN counts as too fast: no torque on a doubt).
        """
        if not math.isfinite(tau_cmd):
            self.last_Nm = 0.0
            return None
        c = self.limits
        speed = abs(math.degrees(omega_rad_s)) if math.isfinite(omega_rad_s) else math.inf
        too_fast = speed > c.max_speed_deg_s
        if too_fast and not self._too_fast:
            self._event(k, t, "motor_speed_guard", f"knee at {speed:.0f} deg/s, above {c.max_speed_deg_s:g} deg/s; "
                        "motor torque off")  # fmt: skip
        elif not too_fast and self._too_fast:
            self._event(k, t, "motor_speed_guard_cleared", f"knee at {speed:.0f} deg/s again")
        self._too_fast = too_fast
        if too_fast or not may_control:
            return self._sent(0.0, slewed=False)
        tau = tau_cmd
        if abs(tau) > c.tau_max_Nm:
            self._event(k, t, "motor_limit", f"torque command {tau:.2f} N m limited to +-{c.tau_max_Nm:g} N m")
            tau = math.copysign(c.tau_max_Nm, tau)
        rise = c.max_slew_Nm_per_s * self.dt
        last = self.last_Nm
        away = abs(tau) > abs(last) and (tau * last >= 0.0)  # growing on the same side (or from zero)
        if away and abs(tau) > abs(last) + rise:
            if not self._slewing:
                self._event(k, t, "motor_slew", f"torque {tau:.2f} N m rises faster than {c.max_slew_Nm_per_s:g} "
                            f"N m/s; limited to {math.copysign(abs(last) + rise, tau):.2f} N m")  # fmt: skip
            return self._sent(math.copysign(abs(last) + rise, tau), slewed=True)
        if tau * last < 0.0 and abs(tau) > rise:  # a reversal: through zero, then at most one step beyond
            if not self._slewing:
                self._event(k, t, "motor_slew", f"torque reverses to {tau:.2f} N m; limited to "
                            f"{math.copysign(rise, tau):.2f} N m")  # fmt: skip
            return self._sent(math.copysign(rise, tau), slewed=True)
        return self._sent(tau, slewed=False)

    def _sent(self, tau: float, *, slewed: bool) -> float:
        self.last_Nm = tau
        self._slewing = slewed
        return tau
