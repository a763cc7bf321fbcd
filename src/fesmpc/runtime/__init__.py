"""The session loop and what it needs to drive a leg: rigs, clocks, the safety supervisor, the log, taps and
the live monitor. Import from the submodules (``fesmpc.runtime.loop`` ...): importing this package loads none
of them."""

__all__: list[str] = []
