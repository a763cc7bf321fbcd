"""Fatigue-based switching between the quadriceps and the knee motor (the hybrid machine; Kirsch, Alibeji,
Dicianno and Sharma, ACC 2016: hand over to the motor when a fatigue estimate says the muscle's torque has
dropped markedly, and back once it has recovered).

:class:`SwitchingLaw` is the rule: FES -> motor when the estimated fitness falls below ``to_motor_below``, back
to FES when it rises above ``to_fes_above`` (hysteresis), never sooner than ``min_dwell_s`` after the last
hand-over, each hand-over a linear cross-fade over ``crossfade_s`` so that the muscle's torque, which follows
the stimulation with the activation time constant, is not dropped or added at once. :class:`Switcher` applies
it sample by sample; :class:`SwitchingController` runs a tracking controller for each actuator (a PID or an
NMPC on the stimulation, a PID in N m on the motor) and blends their commands by the switcher's weights.

The defaults, for the chapter's participants holding 40 deg with the 15 lb load (the hybrid protocol):

- ``to_motor_below = 0.75``. P1's quadriceps produces at most about 42 N m at 40 deg (``u = 1``) and the leg
  with the load needs 26.6 N m, so FES alone cannot hold it once the fitness is below about 0.63; at 0.75 the
  muscle still has a fifth of the torque it needs in reserve, and the hand-over happens while it can.
- ``to_fes_above = 0.95``: back once the muscle has nearly recovered. With the motor holding the leg (no
  stimulation) the fitness recovers as ``1 - mu ~ exp(-t / T_rec)``, from 0.75 to 0.95 in ``T_rec ln 5``
  (80 s for ``T_rec = 50 s``): the muscle then works again for about as long as it rested.
- ``min_dwell_s = 10``: an estimate that hovers at a threshold (the observer's noise) cannot make the
  actuators chatter; short beside the fatigue and recovery time constants (50-90 s).
- ``crossfade_s = 0.5``: about three activation time constants (``Ta`` = 0.15-0.18 s), by which the muscle's
  torque has followed its stimulation to within 5 %.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

from ..defaults import DT_S
from ..errors import InputError
from ..model import KneeModel
from ..model.actuators import Actuators
from .base import Controller, InvalidEstimateError, StepInfo
from .hybrid_nmpc import MotorNMPC
from .reference import ReferenceTrajectory

__all__ = ["SwitchingLaw", "Switcher", "Handover", "FitnessSource", "SwitchingController", "holding_stimulation"]

Active = Literal["fes", "motor"]


@dataclass(frozen=True)
class SwitchingLaw:
    """When to hand the leg from the quadriceps to the motor and back.

    Parameters
    ----------
    to_motor_below : float
        Fitness below which the motor takes over [-], in (0, 1).
    to_fes_above : float
        Fitness above which the muscle takes over again [-], in (``to_motor_below``, 1].
    min_dwell_s : float
        Shortest time between two hand-overs [s], at least ``crossfade_s``.
    crossfade_s : float
        Duration of a hand-over [s] (0: at once), at most 10 s.
    """

    to_motor_below: float = 0.75
    to_fes_above: float = 0.95
    min_dwell_s: float = 10.0
    crossfade_s: float = 0.5

    def __post_init__(self) -> None:
        for name in ("to_motor_below", "to_fes_above", "min_dwell_s", "crossfade_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise InputError(f"SwitchingLaw.{name} must be a finite number, got {value!r}")
        if not 0.0 < self.to_motor_below < 1.0:
            raise InputError(f"SwitchingLaw.to_motor_below must be in (0, 1), got {self.to_motor_below!r}")
        if not self.to_motor_below < self.to_fes_above <= 1.0:
            raise InputError(
                f"SwitchingLaw.to_fes_above must be in (to_motor_below={self.to_motor_below}, 1] (the hysteresis), "
                f"got {self.to_fes_above!r}"
            )
        if not 0.0 <= self.crossfade_s <= 10.0:
            raise InputError(f"SwitchingLaw.crossfade_s must be in [0, 10] s, got {self.crossfade_s!r}")
        if not self.crossfade_s <= self.min_dwell_s <= 3600.0:
            raise InputError(
                f"SwitchingLaw.min_dwell_s must be in [crossfade_s={self.crossfade_s}, 3600] s (a hand-over "
                f"finishes before the next may start), got {self.min_dwell_s!r}"
            )


@dataclass(frozen=True)
class Handover:
    """One hand-over: at sample ``k`` (time ``t_s`` [s]) to actuator ``to``, at estimated fitness ``fitness``."""

    k: int
    t_s: float
    to: Active
    fitness: float


@dataclass
class Switcher:
    """The switching law applied sample by sample.

    Parameters
    ----------
    law : SwitchingLaw
        Thresholds, dwell and cross-fade.
    dt : float
        Sample period [s].
    """

    law: SwitchingLaw = field(default_factory=SwitchingLaw)
    dt: float = DT_S
    active: Active = field(default="fes", init=False)
    handovers: list[Handover] = field(default_factory=list, init=False)
    _last_k: int | None = field(default=None, init=False)

    def reset(self) -> None:
        """Back to FES, no hand-over yet."""
        self.active, self.handovers, self._last_k = "fes", [], None

    def update(self, fitness: float, k: int) -> float:
        """The motor's share of the command at sample ``k`` [-], in [0, 1] (the muscle's is one minus it),
        after a hand-over if the estimated ``fitness`` calls for one.

        Parameters
        ----------
        fitness : float
            The estimated fitness of the muscle now [-].
        k : int
            Sample index (time ``k dt``).

        Raises
        ------
        InvalidEstimateError
            If ``fitness`` is not a finite number (no hand-over is decided on a failed estimate).
        """
        if not math.isfinite(fitness):
            raise InvalidEstimateError(f"the switching law needs a finite fitness estimate, got {fitness!r}")
        law = self.law
        dwell_over = self._last_k is None or (k - self._last_k) * self.dt >= law.min_dwell_s
        if dwell_over:
            if self.active == "fes" and fitness < law.to_motor_below:
                self._switch("motor", fitness, k)
            elif self.active == "motor" and fitness > law.to_fes_above:
                self._switch("fes", fitness, k)
        return self.motor_share(k)

    def motor_share(self, k: int) -> float:
        """The motor's share at sample ``k`` [-] without deciding anything: 0 or 1 between hand-overs, a
        linear ramp over ``crossfade_s`` after one."""
        target = 1.0 if self.active == "motor" else 0.0
        if self._last_k is None:
            return target
        samples = self.law.crossfade_s / self.dt
        progress = 1.0 if samples <= 0 else min(1.0, (k - self._last_k + 1) / samples)
        return target * progress + (1.0 - target) * (1.0 - progress)

    def _switch(self, to: Active, fitness: float, k: int) -> None:
        self.active, self._last_k = to, k
        self.handovers.append(Handover(k, k * self.dt, to, float(fitness)))


class FitnessSource(Protocol):
    """Where the fitness estimate comes from (the session's estimator: the fatigue observer)."""

    @property
    def fitness(self) -> float:
        """The estimated fitness of the muscle [-] (NaN: not estimated)."""
        ...


def holding_stimulation(model: KneeModel, fitness: FitnessSource, u_max: float) -> Callable[[float], float]:
    """A feedforward for the stimulation's PID: ``theta_ref -> u`` [-], the stimulation that holds the leg at
    ``theta_ref`` when the muscle's fitness is the estimate now (the fresh muscle's equilibrium activation over
    the fitness: the muscle's torque is the fitness times its torque), at most ``u_max``.

    Parameters
    ----------
    model : KneeModel
        The controller's model (fresh muscle, with the load).
    fitness : FitnessSource
        The fitness estimate.
    u_max : float
        The participant's largest normalised stimulation [-].
    """
    cache: dict[float, float] = {}

    def feedforward(theta_ref: float) -> float:
        if theta_ref not in cache:
            cache[theta_ref] = float(model.equilibrium(theta_ref)[0])
        mu = fitness.fitness
        if not (math.isfinite(mu) and mu > 0.0):
            raise InvalidEstimateError(f"the holding stimulation needs a positive fitness estimate, got {mu!r}")
        return min(u_max, cache[theta_ref] / mu)

    return feedforward


class SwitchingController:
    """FES or the motor by the fitness estimate, each actuator under its own tracking controller.

    The command is ``(stim, motor_Nm) = ((1 - s) u_fes, (1 - m) tau_motor)``: ``s`` the switcher's motor
    share, ``m`` the muscle's share as its torque follows it, ``1 - s`` through the activation's first-order
    lag (time constant ``Ta``), so that the motor takes up what the muscle lets go as the muscle lets go of it
    and the sum stays the torque the leg needs through a hand-over;
    a controller runs while its actuator has a share (its integral does not wind while it cannot act) and is
    reset when it takes over, so that it starts from its feedforward: the motor's PID from the torque that
    holds the leg (``PID.for_motor``), the stimulation's PID from the stimulation that
    holds it at the estimated fitness (``holding_stimulation``); the commands are checked against the
    actuators' bounds.

    Parameters
    ----------
    fes : Controller
        Tracking controller of the stimulation (PID, NMPC), returning normalised stimulation [-].
    motor : Controller
        Tracking controller of the motor, returning its torque [N m] (a :class:`~fesmpc.control.pid.PID` with
        the motor's gains and bounds).
    fitness : FitnessSource
        The fitness estimate (the fatigue observer).
    actuators : Actuators
        The hybrid machine's inputs (``stim``, ``motor_Nm``), whose bounds the commands must keep.
    muscle_lag_s : float
        The muscle's activation time constant ``Ta`` [s] (the participant's).
    law : SwitchingLaw
        When to hand over.
    motor_predicts_muscle : bool
        The motor's controller is a :class:`~fesmpc.control.hybrid_nmpc.MotorNMPC`, which predicts the muscle
        (``switching-nmpc``): it is told the stimulation sent this step, and while the motor takes over its
        torque is sent whole, not scaled by the motor's share (which would count the muscle's lag twice).
    """

    name = "switching"

    def __init__(
        self,
        fes: Controller,
        motor: Controller,
        fitness: FitnessSource,
        actuators: Actuators,
        muscle_lag_s: float,
        law: SwitchingLaw | None = None,
        motor_predicts_muscle: bool = False,
    ) -> None:
        if motor_predicts_muscle and not isinstance(motor, MotorNMPC):
            raise InputError(f"motor_predicts_muscle needs a MotorNMPC as the motor's controller, got {motor!r}")
        self._predicting: MotorNMPC | None = motor if isinstance(motor, MotorNMPC) and motor_predicts_muscle else None
        if actuators.names != ("stim", "motor_Nm"):
            raise InputError(f"switching needs the actuators (stim, motor_Nm), got {actuators.names}")
        if not math.isclose(fes.dt, motor.dt):
            raise InputError(f"both controllers need the same period, got {fes.dt} and {motor.dt} s")
        self.fes, self.motor, self.source, self.actuators = fes, motor, fitness, actuators
        self.dt = fes.dt
        self.horizon = max(fes.horizon, motor.horizon)
        if not (math.isfinite(muscle_lag_s) and 0.0 < muscle_lag_s <= 2.0):
            raise InputError(f"muscle_lag_s must be in (0, 2] s, got {muscle_lag_s!r}")
        self.switcher = Switcher(law or SwitchingLaw(), self.dt)
        self._follow = 1.0 - math.exp(-self.dt / muscle_lag_s)
        self._muscle_share = 1.0
        self._t = 0.0

    def reset(self) -> None:
        """Back to FES; both controllers reset."""
        self.switcher.reset()
        self._muscle_share = 1.0
        self.fes.reset()
        self.motor.reset()

    def warmup(self) -> None:
        """Load both controllers' compiled code."""
        self.fes.warmup()
        self.motor.warmup()

    def set_reference(self, reference: ReferenceTrajectory) -> None:
        """Give both controllers the reference.

        Parameters
        ----------
        reference : ReferenceTrajectory
            Sampled at the control period.
        """
        self.fes.set_reference(reference)
        self.motor.set_reference(reference)

    def step(self, x_est: np.ndarray, k: int) -> np.ndarray:
        """The command ``(stim [-], motor_Nm [N m])`` for the estimate ``x_est`` at sample ``k``.

        Parameters
        ----------
        x_est : ndarray, shape (3,)
            State estimate ``[theta, omega, a]`` [rad, rad/s, -].
        k : int
            Sample index into the reference [-].
        """
        t0 = time.perf_counter()
        before = len(self.switcher.handovers)
        share = self.switcher.update(self.source.fitness, k)
        if len(self.switcher.handovers) > before:  # the controller taking over starts from its feedforward
            (self.motor if self.switcher.active == "motor" else self.fes).reset()
        target = 1.0 - share
        self._muscle_share += self._follow * (target - self._muscle_share)
        if abs(target - self._muscle_share) < 1e-6:  # followed: the other actuator's share is exactly none
            self._muscle_share = target
        fes_share, motor_share = 1.0 - share, 1.0 - self._muscle_share
        # a controller without a share is not stepped: its integral does not wind on an error it cannot act on
        u = float(self.fes.step(x_est, k)) if fes_share > 0.0 else 0.0
        # a motor controller that predicts the muscle takes over whole (it knows the muscle lets go); handing
        # back, its torque fades with the muscle's share as the PID's does, and the stimulation is sent whole
        predictive = self._predicting is not None
        motor_gain = 1.0 if predictive and self.switcher.active == "motor" else motor_share
        fes_gain = 1.0 if predictive and self.switcher.active == "fes" and fes_share > 0.0 else fes_share
        if self._predicting is not None and motor_share > 0.0:
            self._predicting.hold_stimulation(fes_gain * u)  # the stimulation sent this step
        tau = float(self.motor.step(x_est, k)) if motor_share > 0.0 else 0.0
        cmd = self.actuators.check((fes_gain * u, motor_gain * tau))
        self._t = time.perf_counter() - t0
        return cmd

    def info(self) -> StepInfo:
        """Diagnostics of the last step (its time)."""
        return StepInfo(solve_time_s=self._t)
