"""Hardware: stimulator drivers (RehaStim 2 / ScienceMode2, P24 / ScienceMode4) behind one interface, their
serial I/O thread, angle and torque sensors (a serial encoder, LSL, NI-DAQmx), the rig file, and emulators
that speak the devices' real bytes on pseudo-terminals. Import from the submodules."""

__all__: list[str] = []
