"""The safety supervisor between the controller and the stimulator."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

__all__ = ["SupervisorConfig", "Supervisor", "Event"]


@dataclass(frozen=True)
class SupervisorConfig:
    """Limits enforced on every sample.

    Attributes
    ----------
    u_max : float
        Largest normalised stimulation allowed: the participant's hard current limit [-].
    """

    u_max: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 < self.u_max <= 1.0:
            raise ValueError(f"`u_max` must be in (0, 1], got {self.u_max!r}")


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
    """Checks every command before it reaches the stimulator and returns what is actually applied.

    A non-finite command or a controller failure turns the stimulation off; a command above the current
    limit is limited to it. Every intervention is recorded in :attr:`events` with its reason.
    """

    config: SupervisorConfig = field(default_factory=SupervisorConfig)
    events: list[Event] = field(default_factory=list)

    def reset(self) -> None:
        """Forget the events."""
        self.events.clear()

    def event(self, k: int, t: float, kind: str, detail: str) -> None:
        """Record an event."""
        self.events.append(Event(k, t, kind, detail))

    def step(self, u_cmd: float, k: int, t: float) -> float:
        """The stimulation to apply for command ``u_cmd`` at sample ``k`` (time ``t`` [s])."""
        if not math.isfinite(u_cmd):
            self.event(k, t, "invalid_command", f"controller returned {u_cmd!r}; stimulation off")
            return 0.0
        if u_cmd > self.config.u_max:
            self.event(k, t, "current_limit", f"command {u_cmd:.4f} above the limit {self.config.u_max:.4f}")
            return self.config.u_max
        if u_cmd < 0.0:
            self.event(k, t, "negative_command", f"command {u_cmd:.4f} below 0; stimulation off")
            return 0.0
        return u_cmd

    def controller_failed(self, k: int, t: float, err: BaseException) -> float:
        """Stimulation after the controller raised ``err`` (off)."""
        self.event(k, t, "controller_error", f"{type(err).__name__}: {err}; stimulation off")
        return 0.0
