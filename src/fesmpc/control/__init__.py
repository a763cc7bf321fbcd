"""Control: the OCP and its gradient-projection solver, the NMPC, PID and LQR behind one ``Controller``
interface, and the IPOPT reference solver. Import from the submodules (``fesmpc.control.nmpc`` ...)."""

__all__: list[str] = []
