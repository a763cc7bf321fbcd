"""One sample's command through the safety supervisor: the controller's output split into the rig's inputs
(the stimulation, and on a hybrid machine the knee motor's torque), each checked and limited by its rules
(:class:`~fesmpc.runtime.safety.Supervisor` for the stimulation, :class:`~fesmpc.runtime.motor_guard.MotorGuard`
for the torque), and the check, before a session starts, that its rig, motor guard and log agree on the
inputs."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..control.base import Controller
from ..errors import InputError
from .log import SessionLog
from .motor_guard import MotorGuard
from .rig import Rig
from .safety import Supervisor

__all__ = ["Command", "supervised_step", "check_inputs"]


def check_inputs(rig: Rig, guard: MotorGuard | None, log: SessionLog | None) -> None:
    """Refuse a session whose rig, motor guard and log do not agree on the inputs, before anything runs.

    Parameters
    ----------
    rig : Rig
        Its :attr:`~fesmpc.runtime.rig.Rig.inputs` decide: a knee motor needs ``guard`` and a log with the
        motor's columns; without one, ``guard`` must be None.
    guard : MotorGuard or None
        The motor's rules.
    log : SessionLog or None
        The session's log.
    """
    if rig.inputs not in (("stim",), ("stim", "motor_Nm")):
        raise InputError(f"the session loop drives ('stim',) or ('stim', 'motor_Nm'); the rig takes {rig.inputs}")
    motor = "motor_Nm" in rig.inputs
    if motor and guard is None:
        raise InputError("the rig has a knee motor: the session needs its motor guard (motor_guard=MotorGuard(...))")
    if guard is not None and not motor:
        raise InputError(f"a motor guard was given, but the rig has no knee motor (inputs {rig.inputs})")
    if motor and log is not None and "motor_Nm" not in log.columns:
        raise InputError("the rig has a knee motor: its log needs the motor's columns (SessionLog(columns=COLUMNS))")


@dataclass
class Command:
    """One sample's command: what the controller asked and what the supervisor lets through.

    Attributes
    ----------
    u_cmd : float
        The controller's stimulation [-] (NaN: it did not run).
    u : float
        The stimulation to send [-].
    step_time : float
        The controller's time [s] (NaN: it did not run).
    tau_cmd : float
        The controller's motor torque [N m] (NaN: it did not run, or there is no motor).
    tau : float
        The motor torque to send [N m].
    """

    u_cmd: float = math.nan  # the controller's stimulation [-] (NaN: it did not run)
    u: float = 0.0  # the stimulation sent [-]
    step_time: float = math.nan  # the controller's time [s]
    tau_cmd: float = math.nan  # the controller's motor torque [N m] (NaN: it did not run, or no motor)
    tau: float = 0.0  # the motor torque sent [N m]


def _split(out: Any, motor: bool) -> tuple[float, float] | None:
    """A controller's output as ``(stimulation, motor torque)``: a number (Python's or numpy's, as before the
    motor existed) is the stimulation alone (the motor, if any, at 0 N m); on a rig with a motor, an array of
    the two; None for anything else."""
    if isinstance(out, (int, float, np.integer, np.floating)) or (isinstance(out, np.ndarray) and out.shape == ()):
        return float(out), 0.0
    if motor and isinstance(out, np.ndarray) and out.shape == (2,):
        return float(out[0]), float(out[1])
    return None


def supervised_step(
    sup: Supervisor,
    guard: MotorGuard | None,
    active: Controller,
    x: np.ndarray,
    k: int,
    t: float,
    ok: bool,
    have_fallback: bool,
) -> Command:
    """Ask the active controller for a command where the supervisor allows it, and check the command.

    The stimulation (0 on any failure) and, on a rig with a knee motor, the motor's torque after ``guard``
    (0 on any failure, and wherever the supervisor does not let the controller act). A controller that raises,
    returns a value outside [0, 1] or a non-finite torque, or a command that is not one of the rig's inputs,
    is a controller failure (the supervisor switches to the fallback or stops the session); that sample gets
    neither stimulation nor torque.

    Parameters
    ----------
    sup : Supervisor
        The stimulation's rules (and the session's events).
    guard : MotorGuard or None
        The motor's rules, on a rig with a knee motor (None: the stimulation alone).
    active : Controller
        The controller or, after a failure, the fallback.
    x : ndarray
        The state estimate ``[theta, omega, a]`` (rad, rad/s, -).
    k : int
        Sample index.
    t : float
        Time of the sample [s].
    ok : bool
        Whether the sample's reading passed the supervisor's checks.
    have_fallback : bool
        Whether a fallback controller can take over from a failing one.
    """
    cmd = Command()
    may = ok and sup.may_control()
    if may:
        t0 = time.perf_counter()
        try:
            out = active.step(x, k)
        except Exception as err:  # noqa: BLE001 - safety: whatever a controller raises, this sample gets no stimulation and the fallback takes over or the session stops
            cmd.step_time = time.perf_counter() - t0
            sup.controller_failed(k, t, f"controller raised {type(err).__name__}: {err}", have_fallback)
            return _motor_off(cmd, guard, k, t, x)
        cmd.step_time = time.perf_counter() - t0
        split = _split(out, guard is not None)
        if split is None:
            inputs = "(stim, motor_Nm)" if guard is not None else "a stimulation"
            sup.controller_failed(k, t, f"controller returned {out!r}, not {inputs}", have_fallback)
            return _motor_off(cmd, guard, k, t, x)
        cmd.u_cmd, cmd.tau_cmd = split
        v = sup.command(cmd.u_cmd, k, t)
        if v is None:
            sup.controller_failed(k, t, f"controller returned {cmd.u_cmd!r}, outside [0, 1]", have_fallback)
            return _motor_off(cmd, guard, k, t, x)
        cmd.u = v
    if guard is not None:
        tau = guard.command(cmd.tau_cmd if may else 0.0, k, t, may_control=may, omega_rad_s=float(x[1]))
        _merge(sup, guard)
        if tau is None:
            cmd.u = 0.0
            sup.controller_failed(k, t, f"controller returned the motor torque {cmd.tau_cmd!r}", have_fallback)
            return _motor_off(cmd, guard, k, t, x)
        cmd.tau = tau
    else:
        cmd.tau_cmd = math.nan
    return cmd


def _motor_off(cmd: Command, guard: MotorGuard | None, k: int, t: float, x: np.ndarray) -> Command:
    """The failed sample's command: no stimulation, and the motor (if any) at 0 N m."""
    cmd.u = 0.0
    if guard is not None:
        cmd.tau = guard.command(0.0, k, t, may_control=False, omega_rad_s=float(x[1])) or 0.0
    return cmd


def _merge(sup: Supervisor, guard: MotorGuard) -> None:
    """The motor guard's interventions become the supervisor's events (one record, one log)."""
    if guard.events:
        sup.events.extend(guard.events)
        guard.events.clear()
