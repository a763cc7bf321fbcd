"""The simulated leg (plant): what a rig would be, in software.

The 4-state model (angle, velocity, activation, fitness) is integrated with RK4 at ``substeps`` per control
period (1 kHz by default), the stimulation held between samples and delayed by the electromechanical delay;
disturbance torques are half-sine pulses; the encoder quantises the angle and may add noise and tremor.
Two kinds: ``exact`` (the controller's own model, ideal sensor) and ``virtual`` (the participant's mismatch
profile: seeded parameter errors, delay, quantisation, slow fatigue; see :func:`virtual_params`).
The plant returns only what a rig would: the measured angle, and the load-cell torque.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from ..defaults import DT_S
from ..errors import InputError
from ..model import KneeModel, KneeParams, Participant
from ..model.kernels import bind
from ..model.params import PARAM_INDEX
from ..model.symbolic import HILL, MuscleModel

__all__ = ["PlantConfig", "Reading", "SimulatedLeg", "virtual_params", "make_plant", "Disturbance", "PERTURBED"]

#: Parameters of the dynamics that the virtual participant perturbs by ``param_spread`` (about 10 %).
PERTURBED: tuple[str, ...] = ("J", "k2", "B1", "B3", "w", "Ta", "c1")
#: Parameters of the static torque balance, perturbed by ``static_spread`` (a few %): identification from
#: static and isometric tests pins these down better than the dynamics.
PERTURBED_STATIC: tuple[str, ...] = ("m", "l", "k1", "Fmax")


@dataclass(frozen=True)
class Disturbance:
    """A half-sine torque pulse on the machine arm (positive = toward flexion).

    Attributes
    ----------
    t_s : float
        Start [s].
    duration_s : float
        Length [s] (a tap: tens of ms).
    peak_Nm : float
        Peak torque [N m].
    """

    t_s: float
    duration_s: float
    peak_Nm: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.t_s) and self.t_s >= 0):
            raise InputError(f"disturbance start must be >= 0 s, got {self.t_s}")
        if not (math.isfinite(self.duration_s) and 0 < self.duration_s <= 10):
            raise InputError(f"disturbance duration must be in (0, 10] s, got {self.duration_s}")
        if not (math.isfinite(self.peak_Nm) and abs(self.peak_Nm) <= 200):
            raise InputError(f"disturbance peak must be within +-200 N m, got {self.peak_Nm}")


@dataclass(frozen=True)
class PlantConfig:
    """Sensor and actuator imperfections of the simulated leg.

    Attributes
    ----------
    substeps : int
        RK4 substeps per control period (10 at 100 Hz = 1 kHz).
    delay_s : float
        Electromechanical delay of the stimulation [s].
    encoder_counts : int or None
        Encoder resolution [counts/rev]; None = ideal angle sensor.
    noise_deg : float
        Standard deviation of white angle-measurement noise [deg].
    torque_noise_Nm : float
        Standard deviation of white load-cell noise [N m] (on the isometric torque).
    tremor_deg, tremor_Hz : float
        Amplitude [deg] and frequency [Hz] of a sinusoidal tremor on the measured angle.
    fatigue : bool
        Whether the fitness state evolves.
    seed : int
        Seed of the measurement noise.
    """

    substeps: int = 10
    delay_s: float = 0.0
    encoder_counts: int | None = None
    noise_deg: float = 0.0
    tremor_deg: float = 0.0
    tremor_Hz: float = 6.0
    fatigue: bool = False
    seed: int = 0
    torque_noise_Nm: float = 0.0

    def __post_init__(self) -> None:
        if not 1 <= self.substeps <= 1000:
            raise InputError(f"`substeps` must be in [1, 1000], got {self.substeps}")
        if not 0 <= self.delay_s <= 0.5:
            raise InputError(f"`delay_s` must be in [0, 0.5] s, got {self.delay_s}")
        if self.encoder_counts is not None and self.encoder_counts < 16:
            raise InputError(f"`encoder_counts` must be >= 16 counts/rev, got {self.encoder_counts}")
        if self.noise_deg < 0 or self.tremor_deg < 0 or self.tremor_Hz <= 0:
            raise InputError("noise and tremor amplitudes must be >= 0 and the tremor frequency > 0")
        if not (math.isfinite(self.torque_noise_Nm) and 0 <= self.torque_noise_Nm <= 20):
            raise InputError(f"`torque_noise_Nm` must be in [0, 20] N m, got {self.torque_noise_Nm}")


@dataclass(frozen=True)
class Reading:
    """What the rig's sensors report at one sample.

    Attributes
    ----------
    t : float
        Time of the sample [s].
    angle_rad : float
        Measured knee flexion angle [rad] (quantised, noisy).
    torque_Nm : float
        Load-cell torque [N m]: the muscle's extension torque in an isometric test, otherwise the external
        torque applied to the arm (a tap).
    seq : int
        Sample number assigned by the rig (-1 if the rig does not number its samples).
    fresh : bool
        False when the rig had no new sample (the values are the last ones received): a stale reading.
    """

    t: float
    angle_rad: float
    torque_Nm: float
    seq: int = -1
    fresh: bool = True


def virtual_params(participant: Participant, seed: int) -> KneeParams:
    """The virtual participant's true leg: the model parameters with the participant's fixed errors
    (``[virtual] param_scale``) and seeded random relative errors (normal, truncated at 2 sigma) of standard
    deviation ``param_spread`` on the dynamics (:data:`PERTURBED`) and ``static_spread`` on the static torque
    balance (:data:`PERTURBED_STATIC`), and ``theta_opt`` shifted by ``static_spread`` rad per sigma.

    Parameters
    ----------
    participant : Participant
        The controller's participant (its parameters and ``[virtual]`` profile).
    seed : int
        Seed; the errors are deterministic given it and the participant's name.
    """
    prof = participant.virtual
    rng = np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(participant.name.encode())]))
    p = participant.params
    changes: dict[str, float] = {}
    for names, spread in ((PERTURBED, prof.param_spread), (PERTURBED_STATIC, prof.static_spread)):
        for name in names:
            z = float(np.clip(rng.standard_normal(), -2.0, 2.0))
            changes[name] = getattr(p, name) * (1.0 + spread * z) * prof.param_scale.get(name, 1.0)
    dz = float(np.clip(rng.standard_normal(), -2.0, 2.0))
    changes["theta_opt"] = p.theta_opt * prof.param_scale.get("theta_opt", 1.0) + prof.static_spread * dz
    changes["c1"] = min(changes["c1"], 0.95)
    return replace(p, **changes)


class SimulatedLeg:
    """A leg on the leg-extension machine, simulated.

    Parameters
    ----------
    params : KneeParams
        The true leg (including any added load).
    dt : float
        Control period: each :meth:`write` advances the leg by ``dt`` [s].
    config : PlantConfig
        Sensor and actuator imperfections.
    disturbances : sequence of Disturbance
        Torque pulses on the arm.
    x0 : array-like, optional
        Initial ``[theta, omega, a, mu]``; default: at rest (passive equilibrium), fresh muscle.
    locked_angle : float, optional
        Isometric test: the arm is locked at this angle [rad].
    muscle : MuscleModel
        Muscle model of the true leg.
    fatigue_slow : float
        Factor (<= 1) on the fatigue rate (the virtual participant's "slow fatigue" in every protocol).
    extra : dict, optional
        Values of the muscle model's ``extra_params`` (as for :class:`~fesmpc.model.KneeModel`).
    """

    #: The inputs it takes, by name (:class:`~fesmpc.model.actuators.Actuators`): the stimulation alone.
    inputs: tuple[str, ...] = ("stim",)

    def __init__(
        self,
        params: KneeParams,
        dt: float = DT_S,
        config: PlantConfig | None = None,
        disturbances: Sequence[Disturbance] = (),
        x0: Sequence[float] | None = None,
        locked_angle: float | None = None,
        muscle: MuscleModel = HILL,
        fatigue_slow: float = 1.0,
        extra: dict[str, float] | None = None,
    ) -> None:
        self.params = params
        self.dt = float(dt)
        self.config = config or PlantConfig()
        self.muscle = muscle
        self._k = bind("fesmpc.plant._kernels", muscle)
        p = params.vector(fatigue=self.config.fatigue)
        if self.config.fatigue:
            p[PARAM_INDEX["fat_rate"]] *= fatigue_slow
        self._p = np.concatenate([p, muscle.extra_vector(extra)])  # user muscles' parameters at the end
        self._pulses = np.array([[d.t_s, d.duration_s, d.peak_Nm] for d in disturbances], dtype=float).reshape(-1, 3)
        self.h = self.dt / self.config.substeps
        self._delay_sub = int(round(self.config.delay_s / self.h))
        self._ring = np.zeros(self._delay_sub + self.config.substeps + 1)
        self._work = np.zeros((5, 4))
        self._rng = np.random.default_rng(self.config.seed)
        self.locked_angle = locked_angle
        self._x0_user = None if x0 is None else np.asarray(x0, dtype=float)
        self.reset()

    def _initial_state(self, x0: np.ndarray | None) -> np.ndarray:
        """The state at t = 0: ``x0`` as given (checked), or at rest with a fresh muscle; a locked arm at its
        angle."""
        if x0 is not None:
            x = x0.copy()
        else:
            rest = KneeModel(self.params).rest_angle
            x = np.array([rest, 0.0, 0.0, 1.0])
        if x.shape != (4,) or not np.all(np.isfinite(x)):
            raise InputError(f"`x0` must be 4 finite numbers [theta, omega, a, mu], got {x}")
        if self.locked_angle is not None:
            x[0], x[1] = self.locked_angle, 0.0
        return x

    def reset(self) -> None:
        """Back to the initial state at t = 0 (noise generator re-seeded)."""
        self.x = self._initial_state(self._x0_user)
        self._step = 0
        self._head = 0
        self._ring[:] = 0.0
        self._rng = np.random.default_rng(self.config.seed)
        self._last_u = 0.0

    @property
    def t(self) -> float:
        """Simulated time [s] (an integer number of control periods, so no drift)."""
        return self._step * self.dt

    def lock(self, angle: float) -> None:
        """Lock the arm at ``angle`` [rad] (isometric test); activation and fitness carry on.

        Parameters
        ----------
        angle : float
            Knee flexion angle [rad] (0 = full extension), in [0, pi]; the velocity is set to 0.
        """
        if not (math.isfinite(angle) and 0.0 <= angle <= math.pi):
            raise InputError(f"lock angle must be in [0, 180] deg, got {math.degrees(angle)!r} deg")
        self.locked_angle = float(angle)
        self.x[0], self.x[1] = self.locked_angle, 0.0

    def unlock(self, *, to_rest: bool = True) -> None:
        """Release the arm. With ``to_rest`` the leg is lowered to its passive rest angle (as the
        experimenter does between tests); otherwise it starts, at rest, from the locked angle.

        Parameters
        ----------
        to_rest : bool, default True
            Move the leg to its passive rest angle (the model's ``rest_angle``) [rad]; otherwise leave it at
            the locked angle. The velocity is 0 either way.
        """
        self.locked_angle = None
        self.x[1] = 0.0
        if to_rest:
            self.x[0] = KneeModel(self.params).rest_angle

    @property
    def state(self) -> np.ndarray:
        """True state ``[theta, omega, a, mu]`` (not available on a real rig; for analysis only)."""
        return self.x.copy()

    def torque(self) -> float:
        """Load-cell torque [N m] now."""
        if self.locked_angle is not None:
            return float(self._k.isometric_torque(self.x, self._p))
        return float(self._k.disturbance(self.t, self._pulses))

    def read(self) -> Reading:
        """Sensor reading at the current time."""
        c = self.config
        theta = self.x[0]
        if c.tremor_deg:
            theta += math.radians(c.tremor_deg) * math.sin(2 * math.pi * c.tremor_Hz * self.t)
        if c.noise_deg:
            theta += math.radians(c.noise_deg) * self._rng.standard_normal()
        if c.encoder_counts:
            q = 2 * math.pi / c.encoder_counts
            theta = round(theta / q) * q
        torque = self.torque()
        if c.torque_noise_Nm and self.locked_angle is not None:
            torque += c.torque_noise_Nm * self._rng.standard_normal()
        return Reading(self.t, float(theta), torque, self._step, True)

    def write(self, u: float) -> None:
        """Apply normalised stimulation ``u`` in [0, 1] for one control period (advances time by ``dt``).

        Parameters
        ----------
        u : float
            Normalised stimulation [-], in [0, 1] (``InputError`` otherwise); held over the period, reaching
            the muscle after the configured delay.
        """
        u = float(u)
        if not (0.0 <= u <= 1.0):  # the supervisor guarantees this; a plant never extrapolates
            raise InputError(f"stimulation must be in [0, 1], got {u!r}")
        w = self._work
        self._head = self._k.advance(
            self.x,
            self._p,
            u,
            self.t,
            self.h,
            self.config.substeps,
            self._delay_sub,
            self._ring,
            self._head,
            self._pulses,
            self.locked_angle is not None,
            w[0],
            w[1],
            w[2],
            w[3],
            w[4],
        )
        self._step += 1
        self._last_u = u

    def simulate(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Run an open-loop record from the current state, as a session would, in one compiled call.

        Returns the true angle [rad] and the load-cell torque [N m] read at each sample before its
        stimulation is applied (no sensor noise or quantisation: what a model predicts); the leg's state and
        time move on by ``len(u)`` periods, as after that many :meth:`write`.

        Parameters
        ----------
        u : ndarray, shape (K,)
            Normalised stimulation of each period [-], in [0, 1].
        """
        u = np.ascontiguousarray(u, dtype=np.float64)
        if u.ndim != 1 or (u.size and not (np.all(u >= 0.0) and np.all(u <= 1.0))):
            raise InputError("stimulation must be a 1-D array of values in [0, 1]")
        theta = np.empty(u.size)
        torque = np.empty(u.size)
        self._head = self._k.simulate(
            self.x,
            self._p,
            u,
            self.h,
            self.config.substeps,
            self._delay_sub,
            self._ring,
            self._head,
            self._pulses,
            self.t,
            self.dt,
            self.locked_angle is not None,
            theta,
            torque,
            self._work,
        )
        self._step += u.size
        if u.size:
            self._last_u = float(u[-1])
        return theta, torque

    def warmup(self) -> None:
        """Load the compiled kernels on scratch copies (no effect on the leg), before a real-time run."""
        w = np.zeros((5, 4))
        x = self.x.copy()
        ring = np.zeros_like(self._ring)
        self._k.advance(
            x,
            self._p.copy(),
            0.0,
            0.0,
            self.h,
            1,
            self._delay_sub,
            ring,
            0,
            self._pulses,
            self.locked_angle is not None,
            w[0],
            w[1],
            w[2],
            w[3],
            w[4],
        )
        self._k.isometric_torque(x, self._p)
        self._k.disturbance(0.0, self._pulses)

    def close(self) -> None:
        """Nothing to release for a simulation (stimulation is simply no longer applied)."""


def make_plant(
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
) -> SimulatedLeg:
    """The plant of a protocol: ``exact`` (the controller's model, ideal sensor) or ``virtual``.

    Parameters
    ----------
    participant : Participant
        Whose leg.
    kind : {"exact", "virtual"}
        The controller's own model with an ideal sensor, or the virtual participant (see
        ``fesmpc.plant.leg.virtual_params`` and the participant's ``[virtual]`` profile).
    dt : float
        Control period [s].
    seed : int
        Seed of the virtual participant and of the measurement noise.
    m_load : float
        Mass added to the arm [kg].
    fatigue : bool
        Fatigue state on at the full rate (the fatigue protocol); the virtual participant also fatigues
        slowly (a quarter of the rate) in every other protocol if its profile says so.
    disturbances : sequence of Disturbance
        Taps on the arm.
    locked_angle : float, optional
        Start locked at this angle [rad] (isometric test).
    x0 : sequence, optional
        Initial ``[theta, omega, a, mu]`` (default: at rest, fresh).
    encoder_counts : int, optional
        Quantise the measured angle with this encoder [counts/rev] (default: the kind's own sensor).
    torque_noise_Nm : float
        Standard deviation of white load-cell noise [N m] (identification tests on a noisy torque cell).
    noise_seed : int, optional
        Seed of the measurement noise alone (default ``seed``): the tests of a battery are the same leg (one
        ``seed``) read by a sensor whose noise does not repeat from one test to the next.
    """
    params, config, slow = plant_setup(
        participant, kind, seed=seed, m_load=m_load, fatigue=fatigue, encoder_counts=encoder_counts,
        torque_noise_Nm=torque_noise_Nm, noise_seed=noise_seed,
    )  # fmt: skip
    return SimulatedLeg(params, dt, config, disturbances, x0=x0, locked_angle=locked_angle, fatigue_slow=slow)


def plant_setup(
    participant: Participant,
    kind: Literal["exact", "virtual"],
    *,
    seed: int,
    m_load: float,
    fatigue: bool,
    encoder_counts: int | None,
    torque_noise_Nm: float,
    noise_seed: int | None,
) -> tuple[KneeParams, PlantConfig, float]:
    """The true leg, its sensors and its fatigue-rate factor for a plant of ``kind`` (the arguments as for
    :func:`make_plant`, which documents them)."""
    if kind == "exact":
        params = participant.params.with_load(m_load)
        config = PlantConfig(fatigue=fatigue, seed=seed)
        slow = 1.0
    elif kind == "virtual":
        prof = participant.virtual
        params = virtual_params(participant, seed).with_load(m_load)
        config = PlantConfig(
            delay_s=prof.delay_s,
            encoder_counts=prof.encoder_counts,
            noise_deg=prof.noise_deg,
            tremor_deg=prof.tremor_deg,
            tremor_Hz=prof.tremor_Hz,
            fatigue=fatigue or prof.fatigue,
            seed=seed,
        )
        slow = 1.0 if fatigue else 0.25
    else:
        raise InputError(f"plant kind must be 'exact' or 'virtual', got {kind!r}")
    config = replace(
        config,
        torque_noise_Nm=float(torque_noise_Nm),
        seed=seed if noise_seed is None else int(noise_seed),
        encoder_counts=config.encoder_counts if encoder_counts is None else int(encoder_counts),
    )
    return params, config, slow
