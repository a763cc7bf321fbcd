"""The chapter's controller timing, the one source of every default horizon and period: the controllers',
the simulated leg's, the rigs', the benchmark's (imports nothing, so the command line can show them in its
help without loading numba, and every layer may use them)."""

__all__ = ["HORIZON", "DT_S"]

#: Stages N of the NMPC horizon (0.5 s at 100 Hz).
HORIZON: int = 50
#: The control period [s] (100 Hz), also the OCP's stage length.
DT_S: float = 0.01
