"""The simulated hybrid leg: the chapter's leg with a knee motor beside the quadriceps.

The state is ``[theta, omega, a, mu, tau_mot]``: the one-input leg's four, and the torque the motor applies
[N m] (positive extends the knee). The command is the vector of :func:`fesmpc.model.actuators.hybrid`:
normalised stimulation [-] (delayed by the electromechanical delay, as on the one-input leg) and the motor's
torque [N m] (applied at once, or through the motor's first-order lag when its ``[motor]`` table gives one).
Everything else (sensors, taps, the isometric lock, fatigue) is the one-input leg's
(:class:`~fesmpc.plant.leg.SimulatedLeg`); the virtual participant's mismatch extends to the motor's friction
and lag (:func:`virtual_motor`).
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import replace
from typing import Literal

import numpy as np

from ..defaults import DT_S
from ..errors import InputError
from ..model import KneeParams, Participant
from ..model.actuators import Actuators, hybrid
from ..model.kernels import bind, load_kernels
from ..model.motor import T_LAG_RANGE_S, MotorParams
from ..model.symbolic import HILL, MuscleModel
from .leg import Disturbance, PlantConfig, SimulatedLeg, plant_setup

__all__ = ["HybridLeg", "virtual_motor", "make_hybrid_plant", "MOTOR_PERTURBED"]

#: Motor parameters the virtual participant's machine perturbs by its ``param_spread``.
MOTOR_PERTURBED: tuple[str, ...] = ("B_Nms_per_rad", "T_lag_s")


def virtual_motor(participant: Participant, seed: int) -> MotorParams:
    """The virtual machine's true motor: the participant's ``[motor]`` with seeded relative errors (normal,
    truncated at 2 sigma, standard deviation ``[virtual] param_spread``) on its friction and its lag (a motor
    without a lag keeps none). Drawn from a stream of their own, so the leg's errors
    (:func:`~fesmpc.plant.leg.virtual_params`) are those of the one-input plant with the same seed.

    Parameters
    ----------
    participant : Participant
        The controller's participant (its ``[motor]`` and ``[virtual]`` tables).
    seed : int
        Seed of the virtual participant.
    """
    rng = np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(participant.name.encode()), 1]))
    spread = participant.virtual.param_spread
    m = participant.motor
    changes = {}
    for name in MOTOR_PERTURBED:
        z = float(np.clip(rng.standard_normal(), -2.0, 2.0))
        changes[name] = getattr(m, name) * (1.0 + spread * z)
    if m.lagged:
        changes["T_lag_s"] = float(np.clip(changes["T_lag_s"], *T_LAG_RANGE_S))
    return replace(m, **changes)


class HybridLeg(SimulatedLeg):
    """A leg on a hybrid leg-extension machine (FES + knee motor), simulated.

    Parameters
    ----------
    params : KneeParams
        The true leg (including any added load).
    motor : MotorParams
        The true motor.
    dt, config, disturbances, locked_angle, muscle, fatigue_slow, extra
        As for :class:`~fesmpc.plant.leg.SimulatedLeg`.
    x0 : array-like, optional
        Initial ``[theta, omega, a, mu]`` or ``[theta, omega, a, mu, tau_mot]`` (the applied motor torque [N m]
        0 if not given); default: at rest, fresh muscle, motor off.
    """

    def __init__(
        self,
        params: KneeParams,
        motor: MotorParams,
        dt: float = DT_S,
        config: PlantConfig | None = None,
        disturbances: Sequence[Disturbance] = (),
        x0: Sequence[float] | None = None,
        locked_angle: float | None = None,
        muscle: MuscleModel = HILL,
        fatigue_slow: float = 1.0,
        extra: dict[str, float] | None = None,
    ) -> None:
        self.motor = motor
        #: The command vector this leg takes (stimulation, then the motor's torque).
        self.actuators: Actuators = hybrid(motor)
        self.inputs = self.actuators.names
        super().__init__(params, dt, config, disturbances, x0, locked_angle, muscle, fatigue_slow, extra)
        if muscle is HILL:
            self._hk = bind("fesmpc.plant._kernels_hybrid")
        else:
            model = load_kernels(muscle, hybrid=True).__name__
            self._hk = bind(
                "fesmpc.plant._kernels_hybrid", muscle, imports={"fesmpc.model._kernels_hill_hybrid": model}
            )
        self._p = np.concatenate([self._p, motor.vector()])  # the motor's parameters after the muscle's
        self._work = np.zeros((5, 5))

    def _initial_state(self, x0: np.ndarray | None) -> np.ndarray:
        if x0 is None or x0.shape != (5,):
            return np.append(super()._initial_state(x0), 0.0)  # the motor off
        if not np.isfinite(x0[4]):
            raise InputError(f"`x0` must be finite numbers [theta, omega, a, mu, tau_mot], got {x0}")
        return np.append(super()._initial_state(x0[:4]), x0[4])

    def torque(self) -> float:
        """Load-cell torque [N m] now: on a locked arm the muscle's and the motor's together."""
        if self.locked_angle is not None:
            return float(self._hk.isometric_torque(self.x, self._p))
        return super().torque()

    def write(self, u: float | Sequence[float] | np.ndarray) -> None:
        """Apply a command for one control period (advances time by ``dt``).

        Parameters
        ----------
        u : float or sequence of 2 floats
            ``(stim, motor_Nm)``: normalised stimulation in [0, 1] [-] and the motor's torque in
            ``[-tau_max, tau_max]`` [N m]; a float is the stimulation alone with the motor at 0 N m. Outside
            the bounds is an :class:`~fesmpc.errors.InputError` naming the input (the supervisor bounds a
            session's commands; a plant never extrapolates).
        """
        cmd = self.actuators.check((u, 0.0) if isinstance(u, (int, float)) else u)
        self._head = self._hk.advance(
            self.x, self._p, cmd[0], cmd[1], self.t, self.h, self.config.substeps, self._delay_sub, self._ring,
            self._head, self._pulses, self.locked_angle is not None, self.motor.lagged, self._work,
        )  # fmt: skip
        self._step += 1
        self._last_u = float(cmd[0])

    def simulate(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Run an open-loop record from the current state (as :meth:`SimulatedLeg.simulate`).

        Parameters
        ----------
        u : ndarray, shape (K,) or (K, 2)
            Each period's command: the stimulation alone (the motor at 0 N m) or ``(stim, motor_Nm)``.
        """
        cmds = np.asarray(u, dtype=np.float64)
        if cmds.ndim == 1:
            cmds = np.column_stack([cmds, np.zeros(cmds.size)])
        if cmds.ndim != 2 or cmds.shape[1] != 2:
            raise InputError(f"commands must have shape (K,) or (K, 2), got {np.shape(u)}")
        theta = np.empty(len(cmds))
        torque = np.empty(len(cmds))
        for k, cmd in enumerate(cmds):
            theta[k], torque[k] = self.x[0], self.torque()
            self.write(cmd)
        return theta, torque

    def warmup(self) -> None:
        """Load the compiled kernels on scratch copies (no effect on the leg), before a real-time run."""
        x, ring = self.x.copy(), np.zeros_like(self._ring)
        self._hk.advance(x, self._p.copy(), 0.0, 0.0, 0.0, self.h, 1, self._delay_sub, ring, 0, self._pulses,
                         False, self.motor.lagged, np.zeros((5, 5)))  # fmt: skip
        self._hk.isometric_torque(x, self._p)
        self._k.disturbance(0.0, self._pulses)  # the free arm's load cell (the one-input leg's kernel)


def make_hybrid_plant(
    participant: Participant,
    kind: Literal["exact", "virtual"],
    *,
    dt: float = DT_S,
    seed: int = 0,
    m_load: float = 0.0,
    fatigue: bool = False,
    disturbances: Sequence[Disturbance] = (),
    locked_angle: float | None = None,
    x0: Sequence[float] | None = None,
    encoder_counts: int | None = None,
    torque_noise_Nm: float = 0.0,
    noise_seed: int | None = None,
) -> HybridLeg:
    """The hybrid plant of a protocol: the leg of :func:`~fesmpc.plant.leg.make_plant` with the participant's
    ``[motor]``, exact or, for ``virtual``, :func:`virtual_motor` (the same seed).

    Parameters
    ----------
    participant, kind, dt, seed, m_load, fatigue, disturbances, locked_angle, encoder_counts, torque_noise_Nm
        As for :func:`~fesmpc.plant.leg.make_plant`.
    noise_seed : int, optional
        As for :func:`~fesmpc.plant.leg.make_plant`.
    x0 : sequence, optional
        Initial ``[theta, omega, a, mu]`` or ``[theta, omega, a, mu, tau_mot]`` (default: at rest, fresh, motor
        off).
    """
    params, config, slow = plant_setup(
        participant, kind, seed=seed, m_load=m_load, fatigue=fatigue, encoder_counts=encoder_counts,
        torque_noise_Nm=torque_noise_Nm, noise_seed=noise_seed,
    )  # fmt: skip
    motor = participant.motor if kind == "exact" else virtual_motor(participant, seed)
    return HybridLeg(params, motor, dt, config, disturbances, x0, locked_angle, fatigue_slow=slow)
