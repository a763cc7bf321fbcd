"""The settings of one trial, declared once: :class:`RunConfig`.

Every option is a field made with :func:`~fesmpc.options.option`: its help text, its rule and its default are
written here and nowhere else. :func:`~fesmpc.experiments.run.run_protocol` passes its keyword arguments
through to it, and ``fesmpc run`` and ``fesmpc collect-id`` build their options from its fields. Building a
``RunConfig`` checks every field (an :class:`~fesmpc.errors.InputError` names the field, the rule and the
value), the options that exclude each other, and the rig (:func:`~fesmpc.runtime.rig_choice.parse_rig`: a
rig file is read and validated here, before anything is opened).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

from ..defaults import DT_S
from ..errors import InputError
from ..model.participants import Participant
from ..options import check_options, choice, documented, flag, integer, number, option, optional, text
from ..runtime.rig_choice import RigChoice, SimulatedLegChoice, parse_rig

if TYPE_CHECKING:  # the protocols' module (with the model's SciPy) is loaded when a protocol is
    from .idprotocols import IdentificationProtocol
    from .protocols import Protocol

__all__ = ["RunConfig", "CONTROLLERS", "MOTOR_CONTROLLERS", "PLANTS", "OBSERVERS", "STEP_RULES"]

CONTROLLERS = ("nmpc", "pid", "lqr", "switching-pid", "switching-nmpc", "hybrid-nmpc")
#: The controllers of the hybrid machine (a protocol with the knee motor), each on its own fatigue observer.
MOTOR_CONTROLLERS = ("switching-pid", "switching-nmpc", "hybrid-nmpc")
PLANTS = ("exact", "virtual")
OBSERVERS = ("none", "offset", "fatigue")
STEP_RULES = ("adaptive", "bb", "newton")

_HALF_PERIOD_MS = 500.0 * DT_S


def _is_protocol(value: Any) -> bool:
    from .idprotocols import IdentificationProtocol
    from .protocols import Protocol

    return isinstance(value, Protocol | IdentificationProtocol)


def _is_participant(value: Any) -> bool:
    return isinstance(value, Participant)


@documented
@dataclass(frozen=True)
class RunConfig:
    """Settings of one trial (what ``fesmpc run`` parses into, and what ``run_protocol`` passes on).

    Each option's meaning, unit and rule are declared once, with its field; the parameters below are made from
    those declarations when the module is imported (and ``fesmpc run --help`` shows the same texts).
    :attr:`rig_choice` is the ``rig`` parsed once (kept in ``parsed_rig``: None when built, or a choice parsed
    before, which must be the rig's); :meth:`replace` makes a checked copy.
    """

    protocol: str | Protocol | IdentificationProtocol = option(
        "regulation",
        "built-in protocol (regulation, steps, disturbance, fatigue; the identification tests id-*) or a "
        "protocol file (.toml)",
        text(also=_is_protocol, must="must be a protocol name, a protocol file or a Protocol"),
    )
    participant: str | Participant = option(
        "P1",
        "built-in participant (P1, P2, P3) or a participant file (.toml)",
        text(also=_is_participant, must="must be a participant name, a participant file or a Participant"),
    )
    plant: Literal["exact", "virtual"] = option(
        "exact",
        "simulated leg: the controller's own model with an ideal sensor, or the virtual participant",
        choice(*PLANTS),
    )
    controller: Literal["nmpc", "pid", "lqr", "switching-pid", "switching-nmpc", "hybrid-nmpc"] = option(
        "nmpc",
        "feedback law (identification tests, id-*, are open loop and ignore it); with the knee motor (protocol "
        "hybrid): switching-pid and switching-nmpc switch between the muscle and the motor on the fatigue "
        "observer's fitness, a PID or an NMPC on each; hybrid-nmpc shares the work between them in one NMPC",
        choice(*CONTROLLERS),
    )
    iterations: int = option(5, "NMPC gradient iterations per 10 ms step", integer(1, 1000))
    step: Literal["adaptive", "bb", "newton"] = option(
        "adaptive", "NMPC step rule (adaptive: the chapter's; newton: projected Gauss-Newton)", choice(*STEP_RULES)
    )
    terminal: Literal["fixed", "per_reference"] = option(
        "fixed",
        "NMPC terminal weight: the protocol's terminal angle (the chapter: 40 deg) or re-linearised per reference",
        choice("fixed", "per_reference"),
    )
    seed: int = option(
        0,
        "seed of the virtual participant (parameter errors, noise)",
        integer(0, must="must be a non-negative integer"),
    )
    velocity_filter_s: float | None = option(
        0.02,
        "low-pass time constant of the velocity estimate [s]",
        optional(number(0.0, 1.0, lo_open=True, must="must be None or a time constant in (0, 1] s")),
        metavar="S",
    )
    preview: bool = option(False, "NMPC sees reference changes over its horizon (the chapter: it does not)", flag())
    rig: str | None = option(
        None,
        "drive a network rig, udp://HOST:PORT (e.g. fesmpc rig-sim), or the stimulator and sensors of a rig file "
        "(RIG.toml; e.g. from fesmpc device-sim); default: the in-process simulated leg",
        optional(text(must="must be udp://HOST:PORT or the path of a rig file")),
    )
    rig_spin_ms: float = option(
        0.8,
        "with a network rig: poll the socket instead of sleeping for up to this long after each sample is due "
        "[ms] (0: always sleep)",
        number(
            0.0,
            _HALF_PERIOD_MS,
            hi_open=True,
            must=f"must be in [0, {_HALF_PERIOD_MS:g}) ms (below half the {DT_S * 1000:g} ms period)",
        ),
    )
    realtime: bool = option(False, "pace the simulated leg at 100 Hz in real time (a rig always is)", flag())
    log: str | None = option(None, "crash-safe session log (JSON lines) at this path", optional(text()))
    stop_file: str | None = option(
        None, "stop (stimulation off) as soon as this file exists", optional(text()), metavar="PATH"
    )
    fallback: Literal["none", "pid"] = option(
        "none",
        "controller taking over if the main one fails (none: the session stops)",
        choice("none", "pid", must="must be 'none' or 'pid'"),
    )
    lsl: bool = option(False, "publish every sample and event as Lab Streaming Layer streams", flag())
    realtime_priority: bool = option(
        False,
        "SCHED_FIFO, pinned core and locked memory for the loop (and a hardware rig's I/O thread) where allowed; "
        "what was granted is in the metadata",
        flag(),
    )
    plant_participant: str | Participant | None = option(
        None,
        "the simulated leg follows this participant (name or file) while the controller uses --participant: a "
        "model-mismatch study",
        optional(text(also=_is_participant, must="must be a participant name, a participant file or a Participant")),
    )
    encoder_counts: int | None = option(
        None,
        "simulated leg, identification tests: quantise the angle with this encoder [counts/rev] (default: the "
        "plant's own)",
        optional(integer(16, must="must be an integer >= 16 counts/rev")),
        metavar="N",
    )
    torque_noise_Nm: float = option(
        0.0,
        "simulated leg, identification tests: white load-cell noise [N m] in isometric tests",
        number(0.0, 20.0, must="must be in [0, 20] N m"),
        metavar="SD",
    )
    observer: Literal["none", "offset", "fatigue"] = option(
        "none",
        "NMPC's observer: none (the chapter's estimator), offset (EKF of a torque offset: offset-free NMPC) or "
        "fatigue (EKF of the fitness and a torque offset: fatigue-aware NMPC)",
        choice(*OBSERVERS),
    )
    fatigue_weight: float | None = option(
        None,
        "with --observer fatigue or --controller hybrid-nmpc: weight on the predicted loss of fitness [J per unit "
        "of fitness] (default 0: track only; hybrid-nmpc 50)",
        optional(number(0.0, must="must be a finite number >= 0")),
        metavar="W",
    )
    motor_weight: float | None = option(
        None,
        "with --controller hybrid-nmpc: weight on the motor's torque in units of its bound (default 1; larger: "
        "the muscle works more)",
        optional(number(0.0, lo_open=True, must="must be a finite number > 0")),
        metavar="W",
    )
    #: The rig, parsed once from ``rig`` (not an option: None when built, then derived; a copy made by
    #: :meth:`replace` keeps it, so that a rig file is read once).
    parsed_rig: RigChoice | None = field(
        default=None,
        repr=False,
        compare=False,
        metadata={
            "doc": "The rig already parsed from ``rig`` (not an option: left None, it is parsed when the "
            "configuration is built; :meth:`replace` passes it on, so that a rig file is read once). A choice "
            "given must be the one of ``rig``."
        },
    )

    def __post_init__(self) -> None:
        check_options(self)
        if self.observer != "none" and self.controller in MOTOR_CONTROLLERS:
            raise InputError(f"`observer`: {self.controller} runs on its own fatigue observer; leave out --observer")
        if self.motor_weight is not None and self.controller != "hybrid-nmpc":
            raise InputError("`motor_weight` weighs the hybrid NMPC's motor torque; it needs --controller hybrid-nmpc")
        if self.observer != "none" and self.controller != "nmpc":
            raise InputError(
                f"the {self.observer} observer feeds the NMPC; controller {self.controller!r} uses the chapter's "
                "estimator (drop --observer or use --controller nmpc)"
            )
        if self.fatigue_weight is not None and self.observer != "fatigue" and self.controller != "hybrid-nmpc":
            raise InputError(
                "`fatigue_weight` needs the fatigue observer (--observer fatigue) or --controller hybrid-nmpc"
            )
        if self.rig is not None:
            if self.plant_participant is not None:
                raise InputError("`plant_participant` sets the simulated leg; a rig has a real one (drop one of them)")
            if self.encoder_counts is not None or self.torque_noise_Nm:
                raise InputError(
                    "`encoder_counts` and `torque_noise_Nm` set the simulated leg's sensors; a rig has real ones"
                )
        if self.parsed_rig is None:
            object.__setattr__(self, "parsed_rig", parse_rig(self.rig))
        elif (None if isinstance(self.parsed_rig, SimulatedLegChoice) else str(self.parsed_rig)) != self.rig:
            raise InputError(f"`parsed_rig` {self.parsed_rig} is not the rig {self.rig!r}")

    def replace(self, **changes: Any) -> RunConfig:
        """A copy with ``changes``, checked like a new one; the rig is parsed again only if it changes.

        Parameters
        ----------
        **changes : Any
            New values of fields (``changes``: name = value).
        """
        if "rig" in changes:
            changes.setdefault("parsed_rig", None)
        return dataclasses.replace(self, **changes)

    @property
    def rig_choice(self) -> RigChoice:
        """The rig, parsed once (a ``fesmpc.runtime.rig_choice.RigChoice``)."""
        assert self.parsed_rig is not None  # set by __post_init__
        return self.parsed_rig

    @property
    def on_rig(self) -> bool:
        """Whether the trial runs on a rig (network or hardware) rather than the in-process leg."""
        return not isinstance(self.rig_choice, SimulatedLegChoice)
