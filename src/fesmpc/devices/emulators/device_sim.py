"""``fesmpc device-sim``: an emulated stimulator and an emulated serial encoder, coupled through the simulated
leg, so that a rig file can be dry-run end to end on this machine.

The stimulator emulator (RehaStim 2 or P24) "delivers" current at each stimulation pulse; the current in force
drives the simulated leg, which a thread advances one control period at a time on the monotonic clock; the
leg's angle comes out of the encoder emulator, quantised to its counts. What differs from the in-process leg
is exactly what a real rig adds: the current changes at the pulse rate (not at the control rate), in the
device's current steps, and the angle is quantised by the encoder.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

from ...defaults import DT_S
from ...errors import InputError
from ...model import Participant, load_participant
from ...plant import SimulatedLeg, make_plant
from ...priority import request_realtime
from .encoder import EncoderEmulator
from .faults import FaultSpec
from .p24 import P24Emulator
from .rehastim2 import RehaStim2Emulator

__all__ = ["DeviceSim", "device_sim_main"]


class DeviceSim:
    """An emulated stimulator and encoder coupled through a simulated leg.

    Parameters
    ----------
    participant : Participant
        The leg's participant (and its current conversion).
    stimulator : {"rehastim2", "p24"}
        Which stimulator to emulate.
    plant : {"exact", "virtual"}
        The simulated leg (see :func:`~fesmpc.plant.make_plant`).
    seed : int
        Seed of the virtual participant.
    dt : float
        Period of the leg's simulation steps [s].
    counts_per_rev : int
        Resolution of the emulated encoder [counts/rev].
    encoder_rate_hz : float
        Lines per second of the emulated encoder [Hz].
    faults : sequence of FaultSpec
        Faults armed in the stimulator emulator at start.
    channel : int
        The stimulation channel that drives the quadriceps (counting from 1).
    """

    def __init__(
        self,
        participant: Participant,
        *,
        stimulator: str = "rehastim2",
        plant: Literal["exact", "virtual"] = "exact",
        seed: int = 0,
        dt: float = DT_S,
        counts_per_rev: int = 4000,
        encoder_rate_hz: float = 500.0,
        faults: Sequence[FaultSpec] = (),
        channel: int = 1,
    ) -> None:
        if stimulator not in ("rehastim2", "p24"):
            raise InputError(f"`stimulator` must be 'rehastim2' or 'p24', got {stimulator!r}")
        self.participant = participant
        self.stimulator_kind = stimulator
        self.dt = float(dt)
        self.channel = int(channel)
        self.counts_per_rev = int(counts_per_rev)
        self.leg: SimulatedLeg = make_plant(participant, plant, dt=dt, seed=seed)
        self._lock = threading.Lock()
        self._u = 0.0
        self._angle = self.leg.read().angle_rad
        emulator = RehaStim2Emulator if stimulator == "rehastim2" else P24Emulator
        self.stim = emulator(on_pulse=self._on_pulse, faults=faults)
        self.encoder = EncoderEmulator(self._angle_now, counts_per_rev=counts_per_rev, rate_hz=encoder_rate_hz)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._gc_was_enabled = False  # the collector's state before start (restored by stop)
        #: Simulation steps the leg thread ran late (more than one period behind) [-].
        self.late_steps = 0

    # ------------------------------------------------------------------ coupling
    def _on_pulse(self, t_s: float, currents_mA: tuple[float, ...]) -> None:
        u = self.participant.stimulation.u_for_current(currents_mA[self.channel - 1])
        with self._lock:
            self._u = u

    def _angle_now(self) -> float:
        with self._lock:
            return self._angle

    def _run(self) -> None:
        period = self.dt
        nxt = time.monotonic() + period
        while not self._stop.is_set():
            delay = nxt - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            elif delay < -period:
                self.late_steps += 1
            with self._lock:
                u = self._u
            self.leg.write(u)
            angle = self.leg.read().angle_rad
            with self._lock:
                self._angle = angle
            nxt += period

    # ------------------------------------------------------------------ life cycle
    def start(self) -> DeviceSim:
        """Start the emulators and the leg, with the hosting process's cyclic garbage collector paused until
        :meth:`stop` (a collection holds every thread of the process: in a test process of some 200,000
        objects a full one takes 60-90 ms, measured, which would stall the emulated devices past their 100 ms
        acknowledgement deadlines; a real device has a processor of its own). Reference counting still frees
        what the emulators allocate."""
        self._gc_was_enabled = gc.isenabled()
        gc.collect()  # now, before anything is timed, and not in the middle of a session
        gc.disable()
        try:
            self.stim.start()
            self.encoder.start()
            self._thread = threading.Thread(target=self._run, name="fesmpc-device-sim-leg", daemon=True)
            self._thread.start()
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        """Stop the leg and the emulators (their ptys close)."""
        self._stop.set()
        try:
            if self._thread is not None:
                self._thread.join(2.0)
            self.encoder.stop()
            self.stim.stop()
        finally:
            if self._gc_was_enabled:  # as it was before start (a DeviceSim inside another leaves it paused)
                gc.enable()

    def __enter__(self) -> DeviceSim:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stats(self) -> dict[str, Any]:
        """What the emulators saw: watchdog trips (and those that stopped stimulation), the longest gap between
        valid packets [s], frames received (and how many were bad), encoder lines sent, and leg steps that ran
        late."""
        stim = self.stim
        return {
            "device": stim.name,
            "watchdog_trips": stim.watchdog_trips,
            "watchdog_stops": stim.watchdog_stops,
            "max_gap_s": stim.max_gap_s,
            "frames": len(stim.frames),
            "bad_frames": sum(1 for f in stim.frames if not f.valid),
            "encoder_lines": self.encoder.lines_sent,
            "leg_late_steps": self.late_steps,
        }

    @property
    def u_delivered(self) -> float:
        """The normalised stimulation the leg receives now [-]."""
        with self._lock:
            return self._u

    def rig_file(self, *, pulse_width_us: float | None = None, frequency_hz: float | None = None) -> str:
        """A rig file (TOML) pointing at the emulators' ptys.

        Parameters
        ----------
        pulse_width_us : float, optional
            Pulse width [us] (default: the participant's).
        frequency_hz : float, optional
            Pulse frequency [Hz] (default: the participant's).
        """
        s = self.participant.stimulation
        pw = s.pulse_width_us if pulse_width_us is None else pulse_width_us
        if self.stimulator_kind == "rehastim2":
            pw = min(pw, 500.0)
        f = s.frequency_Hz if frequency_hz is None else frequency_hz
        return (
            f"# written by fesmpc device-sim for participant {self.participant.name}\n"
            f'[stimulator]\ndevice = "{self.stimulator_kind}"\nport = "{self.stim.port}"\n'
            f"channel = {self.channel}\npulse_width_us = {pw:g}\nfrequency_hz = {f:g}\n\n"
            f'[angle]\ndevice = "serial-encoder"\nport = "{self.encoder.port}"\n'
            f"counts_per_rev = {self.counts_per_rev}\noffset_deg = 0.0\n"
        )


def _argument_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="fesmpc device-sim",
        description=(
            "Emulated stimulator and serial encoder on pseudo-terminals, coupled through the simulated leg; "
            "prints a rig file pointing at them and runs until Ctrl-C or SIGTERM."
        ),
    )
    ap.add_argument("--participant", default="P1", help="built-in name or path to a participant file")
    ap.add_argument("--stimulator", choices=("rehastim2", "p24"), default="rehastim2", help="device to emulate")
    ap.add_argument("--plant", choices=("exact", "virtual"), default="exact", help="the simulated leg")
    ap.add_argument("--seed", type=int, default=0, help="seed of the virtual participant")
    ap.add_argument("--rig-file", default=None, help="also write the rig file here")
    ap.add_argument("--duration-s", type=float, default=math.inf, help="stop after this long [s]")
    ap.add_argument(
        "--realtime-priority",
        action="store_true",
        help="run the emulators and the leg under SCHED_FIFO where allowed (they stand in for devices "
        "with processors of their own)",
    )
    return ap


def device_sim_main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``fesmpc device-sim``.

    Parameters
    ----------
    argv : sequence of str, optional
        Command-line arguments (default: ``sys.argv[1:]``).
    """
    args = _argument_parser().parse_args(argv)
    if args.realtime_priority:  # before the threads start: they inherit the policy
        for problem in request_realtime(fifo_priority=60).problems:
            print(f"# device-sim: real-time priority: {problem}", file=sys.stderr)
    sim = DeviceSim(load_participant(args.participant), stimulator=args.stimulator, plant=args.plant, seed=args.seed)
    stop = threading.Event()

    def _on_signal(signum: int, frame: Any) -> None:
        stop.set()

    old = signal.signal(signal.SIGTERM, _on_signal)
    with sim:
        text = sim.rig_file()
        if args.rig_file:
            Path(args.rig_file).write_text(text)
        sys.stdout.write(text)
        print(f"# device-sim ready: {sim.stim.name} on {sim.stim.port}, encoder on {sim.encoder.port}", flush=True)
        try:
            stop.wait(None if math.isinf(args.duration_s) else args.duration_s)
        except KeyboardInterrupt:
            pass
        finally:
            signal.signal(signal.SIGTERM, old)
        print("# device-sim stats " + json.dumps(sim.stats()), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(device_sim_main())
