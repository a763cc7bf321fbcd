"""Extended Kalman filters that estimate a disturbance (offset-free NMPC) and the muscle's fitness
(fatigue-aware NMPC) beside the knee's state, from the measured angle.

Why an EKF, not moving-horizon estimation: the augmented models are small (4 or 5 states), smooth, with one
measured output, and must be updated within a fraction of the 10 ms period on every sample, on a rig as in
simulation. An EKF step on them costs microseconds, compiled and allocation-free, with the Jacobian of the
same Heun map the controller predicts with; an MHE would need an optimisation per sample (tens to hundreds of
microseconds at least) for what, at this size and noise level, is the same estimate, and its constraint
handling (activation in [0, 1], fitness in [mu_min, 1]) is covered here by keeping the estimate in range.

Two observers (``kind``):

``"offset"``
    ``z = [theta, omega, a, d]``: the chapter's 3-state model and one constant disturbance ``d`` (a random
    walk). ``disturbance="torque"``: a torque offset on the knee [N m], added to the model's ``tau_d`` (it
    absorbs a static torque mismatch: gravity, passive elasticity, muscle strength); ``"gain"``: a relative
    error of the muscle's torque, ``mu = mu_0 (1 + d)``.
``"fatigue"``
    ``z = [theta, omega, a, mu, d]``: the 4-state model, whose fitness ``mu`` follows the participant's
    Riener-type fatigue dynamics (``[fatigue]`` table), and the torque offset ``d``.

Both measure the angle. Where the rig measures the external torque on the arm (the load cell's reading in
free motion, which the simulated leg and the UDP rig report), it enters the prediction as a known input
(``measured_torque=True``), so a tap on the arm is not mistaken for a change of the offset or of the fitness.

Offset-free tracking (Pannocchia & Rawlings 2003; Maeder, Borrelli & Morari 2009) needs the augmented
system, linearised at the target, to be detectable: (i) ``(A, C)`` detectable, and (ii)
``rank [[A, B_d], [C, C_d]] = n + n_d`` (continuous time; ``[[I - A, -B_d], [C, C_d]]`` in discrete time),
which requires ``n_d <= n_y``: at most as many disturbances as measured outputs, and as many as tracked
outputs for zero offset. Here ``n_y = 1`` (the angle, which is also the tracked output), so exactly one
disturbance. :func:`check_offset_free` checks both at every reference angle and says what to change: a gain
disturbance, for instance, is invisible where the muscle is not stimulated (the rest angle), since it
multiplies a zero torque.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from ..errors import InputError
from ..model import KneeModel, Participant
from ..model.kernels import bind, load_kernels
from ..model.params import PARAM_INDEX
from .base import EstimatorBase
from .derivative import InvalidMeasurementError

__all__ = [
    "DisturbanceEKF",
    "EKFNoise",
    "OBSERVERS",
    "DISTURBANCES",
    "UnobservableDisturbanceError",
    "check_offset_free",
]

#: Observer choices of ``fesmpc run --observer``: none (the chapter's estimator), offset, fatigue.
OBSERVERS: tuple[str, ...] = ("none", "offset", "fatigue")
#: Disturbance models of the offset observer.
DISTURBANCES: tuple[str, ...] = ("torque", "gain")

_TAU = PARAM_INDEX["tau_d"]
_MU = PARAM_INDEX["mu"]
# column of the disturbance parameter in the generated fjacd kernels (symbolic.DISTURBANCE_PARAMS order)
_COL = {"torque": 0, "gain": 1}


class UnobservableDisturbanceError(InputError):
    """The chosen disturbance cannot be told from the measured angle (offset-free tracking is impossible)."""


@dataclass(frozen=True)
class EKFNoise:
    """Noise model of the filters (change with ``dataclasses.replace``).

    Process noise is white in continuous time, given as the standard deviation accumulated over one second;
    the filter uses its variance times the period.

    Parameters
    ----------
    angle_rad : float
        Standard deviation of the angle measurement [rad] (encoder quantisation, tremor).
    theta_rad : float
        Process noise of the angle [rad per sqrt(s)].
    omega_rad_s : float
        Process noise of the angular velocity [rad/s per sqrt(s)] (unmodelled torques, model errors).
    activation : float
        Process noise of the activation [1 per sqrt(s)] (recruitment errors, delay).
    disturbance : float
        Random-walk rate of the disturbance [N m per sqrt(s)] for a torque, [1 per sqrt(s)] for a gain: how
        fast the estimate follows a change (the integral action of the offset-free controller).
    fitness : float
        Process noise of the fitness [1 per sqrt(s)] (errors of the fatigue model).
    initial_disturbance : float
        Standard deviation of the disturbance at the start [N m or 1].
    initial_fitness : float
        Standard deviation of the fitness at the start [-].
    """

    angle_rad: float = 1e-3
    theta_rad: float = 1e-3
    omega_rad_s: float = 0.2
    activation: float = 0.05
    disturbance: float = 2.0
    fitness: float = 0.003
    initial_disturbance: float = 3.0
    initial_fitness: float = 0.02

    def __post_init__(self) -> None:
        for name in (
            "angle_rad",
            "theta_rad",
            "omega_rad_s",
            "activation",
            "disturbance",
            "fitness",
            "initial_disturbance",
            "initial_fitness",
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"EKFNoise.{name} must be a finite number > 0, got {v!r}")


def _rank_deficient(M: np.ndarray) -> bool:
    s = np.linalg.svd(M, compute_uv=False)
    return bool(s[-1] <= 1e-9 * max(1.0, s[0]))


def _augmented(model: KneeModel, kind: str, disturbance: str, theta: float) -> tuple[np.ndarray, np.ndarray]:
    """Continuous augmented ``(A_aug, C_aug)`` linearised at the equilibrium holding ``theta``."""
    k = load_kernels(model.muscle)
    a, _ = model.equilibrium(theta)
    if kind == "offset":
        n, p = 3, model.p
        r = k.fjacd3(theta, 0.0, a, a, p)
        scale = 1.0 if disturbance == "torque" else model.mu
    else:
        n, p = 4, model.fatigue_p(fatigue=True)
        r = k.fjacd4(theta, 0.0, a, 1.0, a, p)
        scale = 1.0
    A = np.zeros((n + 1, n + 1))
    # the filter's own layout of the augmented Jacobian
    bind("fesmpc.estimation._ekf_kernels", model.muscle)._augment(r, n, _COL[disturbance], scale, A)
    C = np.zeros((1, n + 1))
    C[0, 0] = 1.0
    return A, C


def check_offset_free(
    model: KneeModel, angles: Iterable[float], *, kind: str = "offset", disturbances: tuple[str, ...] = ("torque",)
) -> None:
    """Check the conditions for offset-free tracking of the angle at each reference angle.

    Parameters
    ----------
    model : KneeModel
        The controller's model.
    angles : iterable of float
        Reference angles [rad].
    kind : {"offset", "fatigue"}
        The observer.
    disturbances : tuple of str
        The disturbance model: names in :data:`DISTURBANCES`, one per tracked output (the angle).

    Raises
    ------
    UnobservableDisturbanceError
        If there are more disturbances than measured outputs, or the augmented system is not detectable (the
        message names the angle and what to change).
    """
    unknown = [d for d in disturbances if d not in DISTURBANCES]
    if unknown:
        raise InputError(f"unknown disturbance {unknown[0]!r}; choose from {', '.join(DISTURBANCES)}")
    if len(disturbances) != 1:
        raise UnobservableDisturbanceError(
            f"{len(disturbances)} disturbances {list(disturbances)} but one measured output (the angle): offset-free "
            'tracking needs exactly as many disturbances as tracked outputs; keep one ("torque" is observable '
            "at every angle)"
        )
    if kind == "fatigue" and disturbances != ("torque",):
        raise InputError(
            "the fatigue observer estimates the fitness and a torque offset; a gain disturbance "
            "would be the fitness again (use disturbances=('torque',))"
        )
    d = disturbances[0]
    for theta in angles:
        A, C = _augmented(model, kind, d, float(theta))
        nz = A.shape[0]
        if _rank_deficient(
            np.block([[A[: nz - 1, : nz - 1], A[: nz - 1, nz - 1 :]], [C[:, : nz - 1], np.zeros((1, 1))]])
        ):
            raise UnobservableDisturbanceError(
                f"a {d} disturbance is not observable at {math.degrees(theta):.1f} deg (rank [[A, B_d], [C, 0]] < "
                f"n + n_d: it does not change the steady angle there"
                + (
                    ", as the muscle is not stimulated at that angle and a gain multiplies a zero torque); use "
                    'disturbance "torque"'
                    if d == "gain"
                    else "); choose another disturbance model"
                )
            )
        for lam in np.linalg.eigvals(A):
            if lam.real >= -1e-9 and _rank_deficient(np.vstack([lam * np.eye(nz) - A, C])):
                raise UnobservableDisturbanceError(
                    f"the augmented system is not detectable at {math.degrees(theta):.1f} deg (mode {lam:.3g} "
                    f"unseen by the angle); choose another disturbance model"
                )


class DisturbanceEKF(EstimatorBase):
    """Extended Kalman filter on the knee's state augmented with a disturbance (and the fitness).

    The observers of offset-free and fatigue-aware NMPC (``kind``; the module ``fesmpc.estimation.ekf``
    describes their models), with the interface of :class:`~fesmpc.StateEstimator`:
    :meth:`~fesmpc.DisturbanceEKF.update` / :meth:`~fesmpc.DisturbanceEKF.invalidate` per sample return the
    estimate ``[theta, omega, a]`` for the controller; :attr:`~fesmpc.DisturbanceEKF.disturbance_Nm`,
    :attr:`~fesmpc.DisturbanceEKF.gain_error` and :attr:`~fesmpc.DisturbanceEKF.fitness` are the rest (the
    session records ``d_est`` and ``mu_est``).

    Parameters
    ----------
    model : KneeModel
        The controller's model (its fitness ``mu`` and torque ``tau_d`` are the nominal values).
    dt : float
        Sampling period [s].
    kind : {"offset", "fatigue"}
        The observer.
    disturbance : {"torque", "gain"}
        The offset observer's disturbance model (the fatigue observer: ``"torque"``).
    noise : EKFNoise
        Noise model.
    measured_torque : bool
        Use the reading's torque (the external torque on the arm, where the rig measures it; NaN: none) as a
        known input of the prediction.
    """

    def __init__(
        self,
        model: KneeModel,
        dt: float,
        kind: Literal["offset", "fatigue"] = "offset",
        *,
        disturbance: Literal["torque", "gain"] = "torque",
        noise: EKFNoise | None = None,
        measured_torque: bool = True,
    ) -> None:
        if kind not in ("offset", "fatigue"):
            raise InputError(f"`kind` must be 'offset' or 'fatigue', got {kind!r}")
        if disturbance not in DISTURBANCES:
            raise InputError(f"`disturbance` must be one of {', '.join(DISTURBANCES)}, got {disturbance!r}")
        if kind == "fatigue" and disturbance != "torque":
            raise InputError("the fatigue observer's disturbance is a torque offset (disturbance='torque')")
        if not (math.isfinite(dt) and 0 < dt <= 0.1):
            raise InputError(f"`dt` must be in (0, 0.1] s, got {dt!r}")
        self.model, self.dt, self.kind, self.disturbance = model, float(dt), kind, disturbance
        self.noise = noise or EKFNoise()
        self.measured_torque = bool(measured_torque)
        self._k = bind("fesmpc.estimation._ekf_kernels", model.muscle)
        self.n = 3 if kind == "offset" else 4
        nz = self.n + 1
        self.p = np.array(model.p if kind == "offset" else model.fatigue_p(fatigue=True), dtype=np.float64)
        self._tau0 = float(self.p[_TAU])
        self._mu0 = float(model.mu)
        self._col = _COL[disturbance]
        self._scale = self._mu0 if disturbance == "gain" else 1.0
        self.z = np.zeros(nz)
        self.P = np.zeros((nz, nz))
        self._work = [np.zeros((nz, nz)) for _ in range(4)]
        self._K = np.zeros(nz)
        nz_ = self.noise
        q = (
            [nz_.theta_rad, nz_.omega_rad_s, nz_.activation]
            + ([nz_.fitness] if kind == "fatigue" else [])
            + [nz_.disturbance]
        )
        self._Qn = np.diag(np.square(q) * self.dt)
        self._Rn = nz_.angle_rad**2
        mu_min = model.params.mu_min
        inf = 1e300
        self._lo = np.array(
            [-inf, -inf, 0.0] + ([mu_min] if kind == "fatigue" else []) + [-inf if disturbance == "torque" else -0.9]
        )
        self._hi = np.array([inf, inf, 1.0] + ([1.0] if kind == "fatigue" else []) + [inf])
        self._tau_meas = 0.0
        self._motor_Nm = 0.0
        self._started = False
        self.innovation = math.nan
        self.reset()

    @classmethod
    def for_participant(
        cls,
        participant: Participant,
        model: KneeModel,
        dt: float,
        kind: Literal["offset", "fatigue"] = "offset",
        **kw: Any,
    ) -> DisturbanceEKF:
        """The observer for ``participant``; the fatigue observer needs the participant's ``[fatigue]`` table.

        Parameters
        ----------
        participant : Participant
            Whose leg (its fatigue parameters are in ``model``).
        model : KneeModel
            The controller's model of that leg.
        dt : float
            Sampling period [s].
        kind : {"offset", "fatigue"}
            The observer.
        **kw
            ``disturbance``, ``noise``, ``measured_torque`` of :class:`DisturbanceEKF`.

        Raises
        ------
        InputError
            A fatigue observer for a participant whose file has no ``[fatigue]`` table.
        """
        if kind == "fatigue" and not participant.has_fatigue_table:
            raise InputError(
                f"participant {participant.name!r} ({participant.source}) has no [fatigue] table, so its fatigue "
                "parameters are defaults, not this person's: add [fatigue] with mu_min, T_fat_s and T_rec_s "
                "(`fesmpc identify` fits them from the id-fatigue test), or use the offset observer"
            )
        return cls(model, dt, kind, **kw)

    # ------------------------------------------------------------------ estimator interface
    @property
    def x(self) -> np.ndarray:
        """The estimate ``[theta, omega, a]`` (a view of the augmented state)."""
        return self.z[:3]

    def reset(self, a0: float = 0.0) -> None:
        """Start over: the next reading initialises the angle; velocity 0, activation ``a0``, disturbance 0,
        fitness 1 (rested), with the initial uncertainties of :class:`EKFNoise`.

        Parameters
        ----------
        a0 : float
            Activation at the start [-].
        """
        nz = self.noise
        self.z[:] = 0.0
        self.z[2] = a0
        if self.kind == "fatigue":
            self.z[3] = 1.0
        var = [nz.angle_rad**2, 0.05**2, 0.02**2] + ([nz.initial_fitness**2] if self.kind == "fatigue" else [])
        var += [nz.initial_disturbance**2 if self.disturbance == "torque" else 0.05**2]
        self.P[:] = np.diag(var)
        self._tau_meas = 0.0
        self._motor_Nm = 0.0
        self._started = False
        self.innovation = math.nan

    def _predict(self, u_sent: float, motor_Nm: float = 0.0) -> None:
        if not math.isfinite(motor_Nm):
            raise InvalidMeasurementError(f"the motor torque held must be finite, got {motor_Nm!r}")
        self._motor_Nm = float(motor_Nm)
        self._set_parameters(self._tau_meas - motor_Nm)  # tau_d flexes; the motor's torque extends
        A1, A2, Phi, T = self._work
        pred = self._k.predict3 if self.kind == "offset" else self._k.predict4
        pred(self.z, self.P, float(u_sent), self.p, self._col, self._scale, self.dt, self._Qn, A1, A2, Phi, T)

    def _set_parameters(self, tau_meas: float) -> None:
        d = self.z[self.n]
        if self.disturbance == "torque":
            self.p[_TAU] = self._tau0 + d + tau_meas
        else:
            self.p[_TAU] = self._tau0 + tau_meas
            self.p[_MU] = self._mu0 * (1.0 + d)

    def update(
        self, theta_meas: float, u_sent: float, torque_Nm: float = math.nan, *, motor_Nm: float = 0.0
    ) -> np.ndarray:
        """Predict over the last period with the stimulation held in it, then correct with the angle.

        Parameters
        ----------
        theta_meas : float
            Measured angle [rad].
        u_sent : float
            Normalised stimulation held since the last sample [-].
        torque_Nm : float
            The rig's torque reading [N m] (the external torque on the arm; NaN: not measured).
        motor_Nm : float
            On the hybrid knee, the motor torque held since the last sample [N m] (positive extends the knee),
            a known input of the prediction like the stimulation; the observer's model is then the knee with
            the motor attached (``MotorParams.attached``). 0 without a motor.

        Returns
        -------
        ndarray, shape (3,)
            ``[theta, omega, a]`` (a view, overwritten by the next update).
        """
        if not math.isfinite(theta_meas):
            raise InvalidMeasurementError(f"measured angle must be finite, got {theta_meas!r}")
        if not self._started:
            self.z[0] = theta_meas
            self._started = True
        else:
            self._predict(u_sent, motor_Nm)
            self.innovation = float(
                self._k.update_angle(self.z, self.P, float(theta_meas), self._Rn, self._K, self._work[3])
            )
            self._k.clamp(self.z, self._lo, self._hi)
        self._tau_meas = float(torque_Nm) if self.measured_torque and math.isfinite(torque_Nm) else 0.0
        return self.x

    def invalidate(self, u_sent: float, *, motor_Nm: float = 0.0) -> np.ndarray:
        """No valid angle this sample: predict only (the uncertainty grows).

        Parameters
        ----------
        u_sent : float
            Normalised stimulation held since the last sample [-].
        motor_Nm : float
            The motor torque held since the last sample [N m] (as in :meth:`update`).
        """
        if self._started:
            self._predict(u_sent, motor_Nm)
            self._k.clamp(self.z, self._lo, self._hi)
        return self.x

    # ------------------------------------------------------------------ what the controller uses
    @property
    def disturbance_Nm(self) -> float:
        """Estimated torque offset [N m] (positive toward flexion); NaN for a gain disturbance."""
        return float(self.z[self.n]) if self.disturbance == "torque" else math.nan

    @property
    def gain_error(self) -> float:
        """Estimated relative error of the muscle's torque [-]; NaN for a torque disturbance."""
        return float(self.z[self.n]) if self.disturbance == "gain" else math.nan

    @property
    def fitness(self) -> float:
        """Estimated fitness ``mu`` [-] (NaN for the offset observer)."""
        return float(self.z[3]) if self.kind == "fatigue" else math.nan

    @property
    def motor_held_Nm(self) -> float:
        """The motor torque held over the last sample [N m] (positive extends the knee; 0 without a motor)."""
        return self._motor_Nm

    def model_disturbance(self) -> tuple[float, float, float]:
        """What the controller's model needs now: ``(tau_d [N m], mu parameter [-], fitness [-])``: the torque
        offset (nominal, estimated and measured), the fitness parameter of the 3-state model, and the fitness
        state (NaN for the offset observer)."""
        self._set_parameters(self._tau_meas)
        return float(self.p[_TAU]), float(self.p[_MU]) if self.kind == "offset" else self.fitness, self.fitness

    def check_references(self, angles: Iterable[float]) -> None:
        """Check offset-free tracking is possible at these reference angles [rad]
        (``fesmpc.estimation.ekf.check_offset_free``).

        Parameters
        ----------
        angles : iterable of float
            Reference angles [rad].
        """
        check_offset_free(self.model, angles, kind=self.kind, disturbances=(self.disturbance,))

    def warmup(self) -> None:
        """Compile the kernels (one predict and update on a copy), so that the first sample is not late."""
        z, P = self.z.copy(), self.P.copy()
        self.update(0.5, 0.0)
        self.update(0.5, 0.0)
        self.z[:], self.P[:] = z, P
        self.reset()
