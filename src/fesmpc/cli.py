"""The ``fesmpc`` command line: a thin layer over the Python API.

Angles on the command line are in degrees. Heavy modules (numba, the kernels) are imported only by the
subcommands that need them, so ``fesmpc --help`` and ``fesmpc --version`` never compile anything.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ._version import __version__
from .control.defaults import DT_S, HORIZON
from .devices.base import DeviceError
from .errors import FesmpcError, InputError

__all__ = ["main", "build_parser"]


def _finite(obj: Any) -> Any:
    """``obj`` with every non-finite float as None (JSON has no NaN: a metric over an empty window, e.g. of a
    session that stopped early, is null)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def _dump(obj: Any) -> str:
    return json.dumps(_finite(obj), indent=2, allow_nan=False)


def _report_compilation() -> None:
    """Tell the user when kernels were compiled in this run (the first after install) rather than loaded."""
    from .kernel_cache import compiled_this_run

    names = compiled_this_run()
    if names:
        print(
            f"note: compiled {len(names)} numba kernel(s) on this first run; they are cached on disk, "
            "so later runs start fast",
            file=sys.stderr,
        )


# ----------------------------------------------------------------------------------- participants
def _cmd_participants(args: argparse.Namespace) -> int:
    from .model import list_participants

    people = list_participants()
    if args.json:
        rows = [
            {
                "name": p.name,
                "source": p.source,
                "description": p.description,
                "I_thr_mA": p.stimulation.I_thr_mA,
                "I_sat_mA": p.stimulation.I_sat_mA,
                "I_max_mA": p.stimulation.I_max_mA,
                "mass_kg": p.params.m,
                "Fmax_N": p.params.Fmax,
            }
            for p in people
        ]
        print(_dump(rows))
    else:
        print(f"{'name':<8} {'I_thr..I_sat [mA]':<18} {'source'}")
        for p in people:
            s = p.stimulation
            print(f"{p.name:<8} {s.I_thr_mA:>5.1f} .. {s.I_sat_mA:<8.1f} {p.source}")
    return 0


# ----------------------------------------------------------------------------------- linearize
def _cmd_linearize(args: argparse.Namespace) -> int:
    import numpy as np

    from .model import LB_TO_KG, KneeModel, load_participant

    part = load_participant(args.participant)
    params = part.params.with_load(args.load_lb * LB_TO_KG) if args.load_lb else part.params
    model = KneeModel(params)
    theta = np.deg2rad(args.angle)
    lin = model.linearize(theta)
    P = model.terminal_weight(theta, part.Q, part.R)
    out = {
        "participant": part.name,
        "angle_deg": args.angle,
        "a_eq": lin.a_eq,
        "u_eq": lin.u_eq,
        "A": lin.A.tolist(),
        "B": lin.B.tolist(),
        "P": P.tolist(),
    }
    if args.json:
        print(_dump(out))
    else:
        np.set_printoptions(precision=5, suppress=True)
        print(f"participant {part.name}, equilibrium at {args.angle:g} deg")
        print(f"a_eq = u_eq = {lin.a_eq:.6f}")
        print(f"A =\n{lin.A}\nB =\n{lin.B}\nP (CARE, Q/R of the participant) =\n{P}")
    _report_compilation()
    return 0


# ----------------------------------------------------------------------------------- solve / bench
def _cmd_solve(args: argparse.Namespace) -> int:
    import numpy as np

    from .control.gpm import GPMSolver, GradientProjection
    from .control.ocp import OCP, InputBox, QuadraticCost
    from .model import LB_TO_KG, KneeModel, load_participant

    part = load_participant(args.participant)
    model = KneeModel(part.params.with_load(args.load_lb * LB_TO_KG) if args.load_lb else part.params)
    theta_ref = math.radians(args.ref)
    a_eq, u_eq = model.equilibrium(theta_ref)
    P = model.terminal_weight(
        math.radians(args.terminal_angle) if args.terminal_angle is not None else theta_ref, part.Q, part.R
    )
    ocp = OCP(
        model, QuadraticCost(part.Q, part.R, P), InputBox(0.0, min(1.0, part.stimulation.u_max)), args.horizon, args.dt
    )
    if args.tol is not None:
        method = GradientProjection(max_iter=args.iterations or 100_000, tol=args.tol, step=args.step)
    else:
        method = GradientProjection(max_iter=args.iterations or 10, step=args.step)
    N = ocp.N
    xdes = np.tile([theta_ref, 0.0, a_eq], (N + 1, 1))
    udes = np.full(N + 1, u_eq)
    x0 = np.array([math.radians(args.theta0), 0.0, 0.0])
    sol = GPMSolver(ocp, method).solve(x0, xdes, udes)
    out = {
        "participant": part.name,
        "theta0_deg": args.theta0,
        "ref_deg": args.ref,
        "N": N,
        "dt_s": args.dt,
        "step": args.step,
        "J": sol.J,
        "J_initial": sol.J_initial,
        "iterations": sol.iterations,
        "grad_norm": sol.grad_norm,
        "status": sol.status.name.lower(),
        "solve_time_us": sol.solve_time_s * 1e6,
        "u": sol.u.tolist(),
        "theta_deg": np.rad2deg(sol.x[:, 0]).tolist(),
    }
    if args.json:
        print(_dump(out))
    else:
        print(f"{part.name}: from {args.theta0:g} deg (at rest) to {args.ref:g} deg, N = {N}, dt = {args.dt} s")
        print(
            f"J = {sol.J:.10g} (from {sol.J_initial:.6g}), {sol.iterations} iterations, "
            f"grad norm {sol.grad_norm:.3g}, {sol.status.value}"
        )
        print("u =", np.array2string(sol.u, precision=4, max_line_width=100))
    _report_compilation()
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from .bench import BenchConfig, format_table, run_benchmark

    cfg = BenchConfig(steps=args.steps, ipopt=not args.no_ipopt)
    res = run_benchmark(cfg, progress=None if args.json else (lambda s: print(f"... {s}", file=sys.stderr)))
    print(_dump(res) if args.json else format_table(res))
    return 0


# ----------------------------------------------------------------------------------- run / reproduce
def _cmd_run(args: argparse.Namespace) -> int:
    from .experiments.run import RunConfig
    from .results import prepare_output_dir

    cfg = RunConfig(
        protocol=args.protocol,
        participant=args.participant,
        plant=args.plant,
        controller=args.controller,
        iterations=args.iterations,
        step=args.step,
        terminal=args.terminal,
        seed=args.seed,
        preview=args.preview,
        observer=args.observer,
        fatigue_weight=args.fatigue_weight,
        rig=args.rig,
        rig_spin_ms=args.rig_spin_ms,
        realtime=args.realtime,
        log=args.log,
        stop_file=args.stop_file,
        fallback=args.fallback,
        lsl=args.lsl,
        realtime_priority=args.realtime_priority,
        plant_participant=args.plant_participant,
        encoder_counts=args.encoder_counts,
        torque_noise_Nm=args.torque_noise_nm,
    )
    if args.rig is not None and args.rig.startswith("udp://"):
        from .runtime.wire import parse_rig_url

        parse_rig_url(args.rig)
    elif args.rig is not None:  # a rig file: checked before anything is opened
        from .devices.rigfile import load_rig_file

        load_rig_file(args.rig).require_angle()
        _quiet_device_libraries()
    if args.rig is not None:
        from .experiments.protocols import Protocol, load_protocol

        if not isinstance(load_protocol(args.protocol), Protocol):  # an identification test on a rig
            _confirm_on_rig(args.participant, [args.protocol])
    monitor = _monitor_for(args)
    out = prepare_output_dir(args.out, overwrite=args.overwrite) if args.out else None
    if monitor is None:
        return _run_and_print(args, cfg, out)
    import tempfile
    from dataclasses import replace

    with tempfile.TemporaryDirectory(prefix="fesmpc-monitor-") as tmp:
        if cfg.log is None:  # a stopped session's result folder is made from its log
            cfg = replace(cfg, log=str(Path(tmp) / "session.jsonl"))
        try:
            monitor.start()
            print(
                f"fesmpc run: live monitor at {monitor.url}"
                + (" (connections without this token are refused)" if monitor.token else " (this machine only)"),
                file=sys.stderr,
            )
            return _run_and_print(args, cfg, out, monitor, Path(tmp))
        finally:
            monitor.shutdown()


def _monitor_for(args: argparse.Namespace) -> Any:
    """The live monitor ``fesmpc run --monitor`` asked for (not started yet), or None; its options checked."""
    if args.monitor is None:
        return None
    from .experiments.protocols import Protocol, load_protocol
    from .runtime.monitor import MonitorConfig, MonitorServer

    if not (math.isfinite(args.monitor_linger) and args.monitor_linger >= 0):
        raise InputError(f"--monitor-linger must be a number of seconds >= 0, got {args.monitor_linger!r}")
    config = MonitorConfig.from_address(args.monitor)
    if not isinstance(load_protocol(args.protocol), Protocol):
        raise InputError(
            "the live monitor does not show identification tests yet (each test's folder holds its "
            "data); leave out --monitor"
        )
    return MonitorServer(config, report=lambda line: print(f"fesmpc run: {line}", file=sys.stderr))


def _save_result(result: Any, folder: Path) -> None:
    """The result folder of ``fesmpc run --out``: time series, metadata, summary and the figure."""
    result.save(folder, overwrite=True)
    from .analysis.figures import plot_trial, save_figure

    save_figure(plot_trial(result), folder / "figure")


def _offer(monitor: Any, args: argparse.Namespace, reason: str, folder: Path | None, log: str | None) -> None:
    """The session is over: the monitor's page offers the result folder (and the log) until the linger ends."""
    monitor.end(reason, folder, [log] if log else [])
    if args.monitor_linger > 0:
        print(
            f"fesmpc run: the session ended ({reason}); its result folder is offered on the monitor's page for "
            f"{args.monitor_linger:g} s (Ctrl-C closes it)",
            file=sys.stderr,
        )
        monitor.linger(args.monitor_linger)


def _run_and_print(
    args: argparse.Namespace, cfg: Any, out: Path | None, monitor: Any = None, tmp: Path | None = None
) -> int:
    """Run ``cfg`` (with the monitor, when given), save and print the result; the exit code."""
    from .experiments.run import run
    from .runtime.loop import EmergencyStop

    try:
        result = run(cfg, operator=_operator_prompt if args.rig is not None else None, monitor=monitor)
    except EmergencyStop as err:
        print(f"fesmpc run: emergency stop ({err}); stimulation is off", file=sys.stderr)
        if monitor is not None and tmp is not None:
            from .runtime.log import log_to_result

            folder = tmp / "result"
            log_to_result(cfg.log, folder)  # what the log holds up to the stop
            if "SIGTERM" in str(err):  # told to end: the monitor goes too
                monitor.end(f"emergency stop: {err}", folder, [cfg.log])
            else:
                _offer(monitor, args, f"emergency stop: {err}", folder, cfg.log)
        return 143
    metrics = result.metrics.to_dict()
    if out is not None:
        _save_result(result, out)
    if args.json:
        print(_dump(metrics))
    else:
        m = result.metrics
        ctrl = result.metadata.get("controller", cfg.controller)  # "open-loop" for an identification test
        print(f"{cfg.protocol} | participant {cfg.participant} | plant {cfg.plant} | controller {ctrl}")
        print("transient RMS [deg]:", ", ".join(f"{v:.3f}" for v in m.transient_rms_deg) or "-")
        print("steady-state RMS [deg]:", ", ".join(f"{v:.3f}" for v in m.ssrms_deg) or "-")
        print(f"RMS current [mA]: {m.rms_current_mA:.2f}")
        if m.ntt_s is not None:
            print(f"peak isometric torque [N m]: {m.peak_torque_Nm:.2f}   NT-T integral [s]: {m.ntt_s:.2f}")
        st = m.step_time_us
        print(
            f"controller time per step [us]: mean {st['mean']:.1f}, median {st['median']:.1f}, "
            f"p99 {st['p99']:.1f}, max {st['max']:.1f}" + (" (chapter: 2000 us average)" if ctrl == "nmpc" else "")
        )
        if out is not None:
            print(f"results written to {out}")
        timing = result.metadata.get("timing", {})
        if result.metadata.get("realtime"):
            print(
                f"real time: {int(timing.get('overruns', 0))} missed deadlines, lateness p99 "
                f"{timing.get('lateness_p99_ms', float('nan')):.3f} ms"
            )
        if result.metadata.get("stop_reason", "completed") != "completed":
            print(f"session stopped early: {result.metadata['stop_reason']}")
    _report_compilation()
    stop_reason = result.metadata.get("stop_reason", "completed")
    if monitor is not None and tmp is not None:
        folder = out
        if folder is None:
            folder = tmp / "result"
            _save_result(result, folder)
        sys.stdout.flush()
        _offer(monitor, args, stop_reason, folder, cfg.log)
    return 0 if stop_reason == "completed" else 3


def _cmd_monitor(args: argparse.Namespace) -> int:
    import tempfile

    from .runtime.log import log_to_result, read_log
    from .runtime.monitor import MonitorConfig, MonitorServer
    from .runtime.replay import check_speed, replay_log

    check_speed(args.speed)
    if not (math.isfinite(args.linger) and args.linger >= 0):
        raise InputError(f"--linger must be a number of seconds >= 0, got {args.linger!r}")
    config = MonitorConfig.from_address(args.listen)
    log = read_log(args.replay)  # a missing or broken log is said before anything listens
    with MonitorServer(config, report=lambda line: print(f"fesmpc monitor: {line}", file=sys.stderr)) as mon:
        print(f"fesmpc monitor: replay of {args.replay} at {mon.url}", file=sys.stderr)
        if not args.no_wait:
            print("fesmpc monitor: the replay starts when a page connects (Ctrl-C quits)", file=sys.stderr)
            if not mon.wait_for_page():
                return 130
        replay_log(log, mon, speed=args.speed)
        stop = log.overview()["stop_reason"]
        with tempfile.TemporaryDirectory(prefix="fesmpc-replay-") as tmp:
            folder = Path(tmp) / "result"
            log_to_result(args.replay, folder)
            mon.end(f"replay of {Path(args.replay).name} ended (the session: {stop})", folder, [args.replay])
        print(
            f"fesmpc monitor: replay ended ({len(log.series)} samples)"
            + (f"; the page stays up for {args.linger:g} s (Ctrl-C closes it)" if args.linger > 0 else ""),
            file=sys.stderr,
        )
        mon.linger(args.linger)
    return 0


def _cmd_log(args: argparse.Namespace) -> int:
    from .runtime.log import log_to_result, read_log

    if args.log_command == "show":
        info = read_log(args.path).overview()
        if args.json:
            print(_dump(info))
        else:
            for k, v in info.items():
                print(f"{k:>12}: {v}")
        return 0
    log_to_result(args.path, args.out, overwrite=args.overwrite)
    print(f"result folder written to {args.out}")
    return 0


def _quiet_device_libraries() -> None:
    """science_mode_4 logs every call at INFO on stderr (a line per keep-alive): warnings only."""
    import logging

    logging.getLogger("science_mode_4").setLevel(logging.WARNING)


def _cmd_stim_check(args: argparse.Namespace) -> int:
    from .devices.base import DeviceError
    from .devices.rigfile import load_rig_file
    from .devices.stimcheck import stim_check
    from .model import load_participant

    rig, part = load_rig_file(args.rig), load_participant(args.participant)
    _quiet_device_libraries()
    try:
        res = stim_check(rig, part, args.current_mA, args.duration_s)
    except DeviceError as err:  # silent or refusing device: not bad input, a failed check
        print(f"fesmpc stim-check: {err}", file=sys.stderr)
        if args.json:
            print(_dump({"ok": False, "error": str(err)}))
        return 3
    if args.json:
        print(_dump(res.to_dict()))
    else:
        print(res.message)
    if not res.ok:
        print(f"fesmpc stim-check: {res.message}", file=sys.stderr)
    return 0 if res.ok else 3


def _cmd_devices(args: argparse.Namespace) -> int:
    from serial.tools import list_ports

    from .devices.lsl import list_lsl_streams

    ports = [{"port": p.device, "description": p.description, "hwid": p.hwid} for p in list_ports.comports()]
    streams = list_lsl_streams(args.lsl_timeout_s)
    if args.json:
        print(_dump({"serial_ports": ports, "lsl_streams": streams}))
    else:
        print("serial ports:" + ("" if ports else " none"))
        for p in ports:
            print(f"  {p['port']:<20} {p['description']} ({p['hwid']})")
        print("LSL streams:" + ("" if streams else " none"))
        for st in streams:
            print("  " + ", ".join(f"{k}={v}" for k, v in st.items()))
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from .workflows.compare import ComparisonConfig
    from .workflows.reproduce import ReproduceConfig, reproduce

    participants = tuple(args.participants.split(","))
    observers = None
    if args.observers:
        if args.seeds < 1 or args.jobs < 1:
            raise InputError(f"--seeds and --jobs must be >= 1, got {args.seeds} and {args.jobs}")
        observers = ComparisonConfig(
            participants=participants,
            seeds=tuple(range(args.seeds)),
            iterations=args.iterations,
            jobs=args.jobs,
            example_participant=participants[min(1, len(participants) - 1)],
        )
    cfg = ReproduceConfig(
        participants=participants,
        iterations=args.iterations,
        seed=args.seed,
        overwrite=args.overwrite,
        observers=observers,
    )
    paths = reproduce(args.out, cfg, progress=not args.no_progress)
    print(f"report: {paths['report_md']}\n        {paths['report_html']}")
    _report_compilation()
    return 0


# ----------------------------------------------------------------------------------- identification
def _ask(prompt: str) -> str:
    """A line from the experimenter at the terminal; a closed input is bad input, not a crash."""
    try:
        return input(prompt)
    except EOFError:
        raise InputError("the experimenter's input closed; nothing more is stimulated") from None


def _operator_prompt(index: int, phase: Any) -> None:
    """Ask the experimenter to set the arm up for a phase on a rig (Enter goes on, Ctrl-C stops)."""
    angle = None if phase.angle is None else math.degrees(phase.angle)
    what = {
        "locked": f"lock the arm at {angle:g} deg (load cell connected)",
        "release": f"lift the leg to {angle:g} deg and hold it; after Enter, let go",
        "free": "unlock the arm and leave the leg free, at rest",
    }[phase.setup]
    _ask(f"phase {index}: {what}, then press Enter (Ctrl-C stops; nothing stimulates meanwhile) ")


def _confirm_on_rig(participant: str, protocols: Sequence[Any]) -> None:
    """Before identification tests on a rig: an experimenter at a terminal, who types the largest current the
    tests will send (the participant's limit), having seen it per test."""
    from .experiments.protocols import load_protocol
    from .model import load_participant

    if not sys.stdin.isatty():
        raise InputError(
            "identification tests on a rig ask the experimenter before each phase: run them from a "
            "terminal (standard input is not one)"
        )
    part = load_participant(participant)
    tops = {}
    for name in protocols:
        proto = load_protocol(name)
        tops[proto.name] = max(float(c.max(initial=0.0)) for c in proto.currents_mA(part, DT_S))
    for name, top in tops.items():
        print(f"  {name}: up to {top:g} mA")
    top = max(tops.values())
    typed = _ask(
        f"participant {part.name}: the tests send up to {top:g} mA (its limit I_max_mA = "
        f"{part.stimulation.I_max_mA:g} mA). Type {top:g} to confirm: "
    ).strip()
    try:
        ok = abs(float(typed) - top) < 1e-9
    except ValueError:
        ok = False
    if not ok:
        raise InputError(f"not confirmed (typed {typed!r}); nothing was stimulated")


def _cmd_collect_id(args: argparse.Namespace) -> int:
    from .experiments.idprotocols import TESTS
    from .experiments.run import RunConfig
    from .identification.battery import collect

    asked = dict.fromkeys(args.tests.split(",") if args.tests else TESTS)  # in order, each once
    tests = [t for t in asked if not (args.skip_fatigue and t == "fatigue")]
    cfg = RunConfig(
        participant=args.participant,
        plant=args.plant,
        seed=args.seed,
        rig=args.rig,
        plant_participant=args.plant_participant,
        encoder_counts=args.encoder_counts,
        torque_noise_Nm=args.torque_noise_nm,
        realtime=args.realtime,
    )
    if args.rig is not None:
        from .identification.battery import BATTERY

        _confirm_on_rig(args.participant, [BATTERY[t] for t in tests if t in BATTERY])
        _quiet_device_libraries()

    def report(test: str, result: Any) -> None:
        stop = result.metadata.get("stop_reason", "completed")
        print(
            f"{test}: {len(result.series)} samples, {result.series.current_mA.max(initial=0):.1f} mA at most"
            + ("" if stop == "completed" else f" -- stopped: {stop}"),
            flush=True,
        )

    results = collect(
        cfg,
        args.out,
        tests=tests,
        rest_s=args.rest_s,
        overwrite=args.overwrite,
        operator=_operator_prompt if args.rig else None,
        progress=report,
    )
    print(
        f"battery written to {args.out} ({len(results)} tests); fit it with: fesmpc identify {args.out} --out FILE.toml"
    )
    _report_compilation()
    done = all(r.metadata.get("stop_reason", "completed") == "completed" for r in results.values())
    return 0 if done and len(results) == len(tests) else 3


def _segment(args: argparse.Namespace) -> Any:
    from .errors import InputError
    from .identification import SegmentInputs, winter_segment

    direct = [args.mass_kg, args.com_m, args.inertia_kgm2]
    table = [args.body_mass_kg, args.shank_length_m]
    if any(v is not None for v in direct) and any(v is not None for v in table):
        raise InputError(
            "give the segment either directly (--mass-kg, --com-m, --inertia-kgm2) or from the "
            "anthropometric table (--body-mass-kg, --shank-length-m), not both"
        )
    if any(v is not None for v in direct):
        if any(v is None for v in direct):
            raise InputError("--mass-kg, --com-m and --inertia-kgm2 go together (all three are needed)")
        return SegmentInputs(args.mass_kg, args.com_m, args.inertia_kgm2, source="given on the command line")
    if any(v is not None for v in table):
        if any(v is None for v in table):
            raise InputError("--body-mass-kg and --shank-length-m go together (Winter's table needs both)")
        return winter_segment(args.body_mass_kg, args.shank_length_m)
    return None


def _cmd_identify(args: argparse.Namespace) -> int:
    from .workflows.identify import IdentifyConfig, run_identify

    cfg = IdentifyConfig(
        data=args.data,
        out=args.out,
        report=args.report,
        segment=_segment(args),
        template=args.template,
        name=args.name,
        closed_loop=not args.no_closed_loop,
        overwrite=args.overwrite,
    )
    o = run_identify(cfg, progress=not args.json)
    r = o.result
    if args.json:
        print(
            _dump(
                {
                    "participant_file": str(o.participant_file),
                    "report": [str(p) for p in o.report],
                    "delay_s": r.delay_s,
                    "simulations": r.simulations,
                    "elapsed_s": r.elapsed_s,
                    "parameters": {n: e.to_dict() for n, e in r.estimates.items()},
                    "rms_residual": r.residual_rms,
                    "closed_loop": {lab: t.metrics.to_dict() for lab, t in o.closed_loop},
                }
            )
        )
    else:
        for n, e in r.estimates.items():
            se = "" if e.se is None else f" +- {e.se:.3g}"
            print(f"  {n:10s} {e.value:12.6g}{se:14s} {e.status}")
        for lab, t in o.closed_loop:
            print(f"closed loop, {lab}: SSRMS {', '.join(f'{v:.3f}' for v in t.metrics.ssrms_deg)} deg")
        print(f"participant file: {o.participant_file}\nreport: {o.report[0]}\n        {o.report[1]}")
    _report_compilation()
    return 0


def _add_sensor_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--encoder-counts",
        type=int,
        default=None,
        help="simulated leg: quantise the angle with this encoder [counts/rev] (default: the plant's own)",
    )
    p.add_argument(
        "--torque-noise-nm",
        type=float,
        default=0.0,
        help="simulated leg: white load-cell noise [N m] in isometric tests (default 0)",
    )


def _cmd_study(args: argparse.Namespace) -> int:
    if args.example:
        from .studies import EXAMPLE

        print(EXAMPLE, end="")
        return 0
    if not args.study or not args.out:
        raise InputError("give a study file and --out DIR (or --example to print one to start from)")
    from .workflows.study import study

    o = study(args.study, args.out, workers=args.workers, scheduler=args.scheduler, progress=not args.no_progress)
    run = o["run"]
    if args.json:
        print(
            _dump(
                {
                    "total": run.total,
                    "ran": run.ran,
                    "skipped": run.skipped,
                    "failed": run.failed,
                    "lost": run.lost,
                    "elapsed_s": run.elapsed_s,
                    "mode": run.mode,
                    "trials": str(run.trials_path),
                    "report": [str(o["report_md"]), str(o["report_html"])],
                }
            )
        )
    else:
        print(
            f"{run.total} trials: {run.ran} run ({run.mode}, {run.elapsed_s:.1f} s), {run.skipped} already done, "
            f"{run.failed} failed now"
            + (f", {run.lost} lost with their worker (rerun to complete)" if run.lost else "")
            + f"\nrows: {run.trials_path}\nreport: {o['report_md']}\n        {o['report_html']}"
        )
    _report_compilation()
    return 0


def _add_study_command(sub: Any) -> None:
    p = sub.add_parser("study", help="a population study: many virtual participants, local processes or Dask")
    p.add_argument("study", nargs="?", help="study file (.toml)")
    p.add_argument("--out", default=None, help="output folder (a rerun on it resumes)")
    p.add_argument("--workers", type=int, default=None, help="local worker processes (default: one per core)")
    p.add_argument("--scheduler", default=None, help="tcp://HOST:PORT of a Dask scheduler")
    p.add_argument("--example", action="store_true", help="print a small example study and exit")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the run's summary as JSON")
    p.set_defaults(func=_cmd_study)


def _add_identification_commands(sub: Any) -> None:
    """``collect-id``, ``identify``."""
    p = sub.add_parser(
        "collect-id",
        help="run the identification battery (pendulum, recruitment, force-angle, "
        "activation, dynamic, fatigue) and save every test",
    )
    p.add_argument("--participant", default="P1", help="whose current limit and range (name or .toml file)")
    p.add_argument("--plant", choices=("exact", "virtual"), default="exact", help="simulated leg")
    p.add_argument("--plant-participant", default=None, help="the simulated leg follows this participant")
    p.add_argument("--rig", default=None, help="a rig file (RIG.toml): the battery on real hardware, with prompts")
    p.add_argument("--seed", type=int, default=0, help="seed of the virtual participant and the sensor noise")
    _add_sensor_options(p)
    p.add_argument("--tests", default=None, help="comma-separated subset of the tests (default: all six)")
    p.add_argument("--skip-fatigue", action="store_true", help="leave the (optional) fatigue test out")
    p.add_argument("--rest-s", type=float, default=60.0, help="rest between tests on a rig [s] (default 60)")
    p.add_argument("--realtime", action="store_true", help="pace the simulated leg in real time")
    p.add_argument("--out", required=True, help="battery folder (one sub-folder per test)")
    p.add_argument("--overwrite", action="store_true", help="allow a non-empty --out folder")
    p.set_defaults(func=_cmd_collect_id)

    p = sub.add_parser("identify", help="fit a participant file to a battery, with a validation report")
    p.add_argument("data", help="battery folder (from fesmpc collect-id)")
    p.add_argument("--out", required=True, help="participant file to write (.toml)")
    p.add_argument("--report", default=None, help="report folder (default: <out stem>_report next to --out)")
    g = p.add_argument_group("segment (not identifiable from kinematics: inputs)")
    g.add_argument("--mass-kg", type=float, default=None, help="shank-foot mass [kg]")
    g.add_argument("--com-m", type=float, default=None, help="knee axis to the shank-foot centre of mass [m]")
    g.add_argument("--inertia-kgm2", type=float, default=None, help="shank-foot inertia about the knee [kg m^2]")
    g.add_argument("--body-mass-kg", type=float, default=None, help="body mass [kg] (Winter's table)")
    g.add_argument("--shank-length-m", type=float, default=None, help="knee to medial malleolus [m] (Winter's table)")
    p.add_argument("--template", default="P1", help="starting values, literature values and weights (default P1)")
    p.add_argument("--name", default=None, help="name of the fitted participant (default: the file's stem)")
    p.add_argument("--no-closed-loop", action="store_true", help="skip the closed-loop check")
    p.add_argument("--overwrite", action="store_true", help="replace an existing file and report")
    p.add_argument("--json", action="store_true", help="print the estimates as JSON")
    p.set_defaults(func=_cmd_identify)


# ----------------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``fesmpc`` (angles in degrees)."""
    parser = argparse.ArgumentParser(
        prog="fesmpc",
        description="Nonlinear MPC of functional electrical stimulation for knee-angle control. "
        "Angles on the command line are knee flexion in degrees (0 = full extension, ~90 = hanging).",
    )
    parser.add_argument("--version", action="version", version=f"fesmpc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _add_model_commands(sub)
    _add_session_commands(sub)
    _add_reproduce_command(sub)
    _add_identification_commands(sub)
    _add_study_command(sub)
    return parser


def _add_model_commands(sub: Any) -> None:
    """``participants``, ``linearize``, ``solve``, ``bench``."""
    p = sub.add_parser("participants", help="list built-in and user participants")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_cmd_participants)

    p = sub.add_parser("linearize", help="equilibrium, linearisation A, B and CARE weight P at an angle")
    p.add_argument("--participant", default="P1", help="built-in name (P1, P2, P3) or path to a .toml file")
    p.add_argument("--angle", type=float, default=40.0, help="knee flexion angle [deg] (default 40)")
    p.add_argument("--load-lb", type=float, default=0.0, help="weight added to the machine arm [lb]")
    p.add_argument("--json", action="store_true", help="print JSON with keys a_eq, u_eq, A, B, P")
    p.set_defaults(func=_cmd_linearize)

    p = sub.add_parser("solve", help="solve one open-loop OCP from rest to a reference")
    p.add_argument("--participant", default="P1", help="built-in name or path to a .toml file")
    p.add_argument("--theta0", type=float, default=90.0, help="initial angle, at rest (omega = a = 0) [deg]")
    p.add_argument("--ref", type=float, default=40.0, help="reference angle held over the horizon [deg]")
    p.add_argument("--iterations", type=int, default=None, help="gradient iterations (default 10; with --tol: the cap)")
    p.add_argument("--tol", type=float, default=None, help="iterate until the projected gradient norm <= TOL")
    p.add_argument(
        "--step",
        choices=("adaptive", "bb", "newton"),
        default="adaptive",
        help="step rule (newton: projected Gauss-Newton)",
    )
    p.add_argument("--horizon", type=int, default=HORIZON, help="stages N (default %(default)s)")
    p.add_argument("--dt", type=float, default=DT_S, help="stage length [s] (default %(default)s)")
    p.add_argument(
        "--terminal-angle", type=float, default=None, help="angle of the CARE terminal weight [deg] (default: --ref)"
    )
    p.add_argument("--load-lb", type=float, default=0.0, help="weight added to the machine arm [lb]")
    p.add_argument("--json", action="store_true", help="print JSON (keys J, iterations, grad_norm, u, ...)")
    p.set_defaults(func=_cmd_solve)

    p = sub.add_parser("bench", help="time the NMPC step against CasADi + IPOPT")
    p.add_argument("--steps", type=int, default=1200, help="closed-loop control steps (default 1200)")
    p.add_argument("--no-ipopt", action="store_true", help="skip the CasADi + IPOPT comparison")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_cmd_bench)


def _add_session_commands(sub: Any) -> None:
    """``run``, ``monitor``, ``log show|convert``, ``rig-sim``."""
    p = sub.add_parser("run", help="run one protocol in simulation and print its metrics")
    p.add_argument("protocol", help="built-in protocol (regulation, steps, disturbance, fatigue) or a .toml file")
    p.add_argument("--participant", default="P1", help="built-in name or path to a .toml file")
    p.add_argument("--plant", choices=("exact", "virtual"), default="exact", help="simulated leg")
    p.add_argument(
        "--plant-participant",
        default=None,
        help="the simulated leg follows this participant (name or file) while the controller uses "
        "--participant: a model-mismatch study",
    )
    p.add_argument(
        "--controller",
        choices=("nmpc", "pid", "lqr"),
        default="nmpc",
        help="feedback law (identification protocols, id-*, are open loop and ignore it)",
    )
    _add_sensor_options(p)
    p.add_argument("--iterations", type=int, default=5, help="NMPC gradient iterations per step (default 5)")
    p.add_argument(
        "--step",
        choices=("adaptive", "bb", "newton"),
        default="adaptive",
        help="NMPC step rule (adaptive: the chapter's; newton: projected Gauss-Newton)",
    )
    p.add_argument(
        "--terminal",
        choices=("fixed", "per_reference"),
        default="fixed",
        help="NMPC terminal weight: the protocol's angle (40 deg) or re-linearised per reference",
    )
    p.add_argument("--preview", action="store_true", help="NMPC sees reference changes over its horizon")
    p.add_argument(
        "--observer",
        choices=("none", "offset", "fatigue"),
        default="none",
        help="NMPC's observer: none (the chapter's estimator), offset (EKF of a torque offset: offset-free "
        "NMPC) or fatigue (EKF of the fitness and a torque offset: fatigue-aware NMPC)",
    )
    p.add_argument(
        "--fatigue-weight",
        type=float,
        default=None,
        metavar="W",
        help="with --observer fatigue: weight on the predicted loss of fitness (default 0: track only)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the virtual participant")
    p.add_argument("--out", default=None, help="write time series, metadata, summary and figure here")
    p.add_argument("--overwrite", action="store_true", help="allow a non-empty --out folder")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.add_argument(
        "--rig",
        default=None,
        help="drive a network rig, udp://HOST:PORT (e.g. fesmpc rig-sim), or "
        "the stimulator and sensors of a rig file (RIG.toml; e.g. from fesmpc device-sim)",
    )
    p.add_argument("--lsl", action="store_true", help="publish every sample and event as LSL streams")
    p.add_argument(
        "--realtime-priority",
        action="store_true",
        help="SCHED_FIFO, pinned core and locked memory where allowed (what was not granted is said)",
    )
    p.add_argument(
        "--rig-spin-ms",
        type=float,
        default=0.8,
        help="with --rig: poll the socket instead of sleeping for up to this long after each "
        "sample is due [ms] (default 0.8; 0: always sleep)",
    )
    p.add_argument("--realtime", action="store_true", help="pace the loop at 100 Hz in real time")
    p.add_argument("--log", default=None, help="crash-safe session log (JSON lines) at this path")
    p.add_argument("--stop-file", default=None, help="stop (stimulation off) as soon as this file exists")
    p.add_argument(
        "--fallback",
        choices=("none", "pid"),
        default="none",
        help="controller taking over if the main one fails (default: stop the session)",
    )
    p.add_argument(
        "--monitor",
        default=None,
        metavar="[HOST:]PORT",
        help="serve a live page of the session with a STOP button (host default 127.0.0.1: this "
        "machine only; any other address prints a token that every connection needs)",
    )
    p.add_argument(
        "--monitor-linger",
        type=float,
        default=300.0,
        metavar="S",
        help="with --monitor: after the session, keep its page and the result folder's download up "
        "for S seconds (default 300; 0: close at once; Ctrl-C closes it sooner)",
    )
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("monitor", help="replay a session log on the live monitor's page")
    p.add_argument("--replay", required=True, metavar="LOG", help="session log (JSON lines, from fesmpc run --log)")
    p.add_argument("--speed", type=float, default=1.0, help="x real time (default 1; up to 1000)")
    p.add_argument(
        "--listen",
        default="127.0.0.1:8765",
        metavar="[HOST:]PORT",
        help="where the page is served (default 127.0.0.1:8765; any other host needs the printed token)",
    )
    p.add_argument(
        "--linger",
        type=float,
        default=300.0,
        metavar="S",
        help="keep the page up S seconds after the replay (default 300; Ctrl-C closes it sooner)",
    )
    p.add_argument("--no-wait", action="store_true", help="start at once (default: when the first page connects)")
    p.set_defaults(func=_cmd_monitor)

    p = sub.add_parser("log", help="inspect or convert a session log")
    logsub = p.add_subparsers(dest="log_command", metavar="ACTION", required=True)
    q = logsub.add_parser("show", help="summarise a log: samples, duration, events, overruns")
    q.add_argument("path", help="log file")
    q.add_argument("--json", action="store_true", help="print JSON (keys samples, duration_s, events, overruns)")
    q.set_defaults(func=_cmd_log)
    q = logsub.add_parser("convert", help="write the result folder (time series, metadata, metrics) of a log")
    q.add_argument("path", help="log file")
    q.add_argument("--out", required=True, help="result folder")
    q.add_argument("--overwrite", action="store_true", help="allow a non-empty --out folder")
    q.set_defaults(func=_cmd_log)

    # listed for --help only: main() hands `fesmpc rig-sim ...` and `fesmpc device-sim ...` to their own parsers
    # before this parser runs (argparse cannot pass options through a subcommand untouched)
    p = sub.add_parser(
        "rig-sim", help="the simulated leg in its own process, behind the UDP rig protocol", add_help=False
    )
    p.add_argument("rest", nargs=argparse.REMAINDER, help="options of the rig simulator (--listen HOST:PORT ...)")
    p = sub.add_parser(
        "device-sim",
        help="emulated stimulator and serial encoder on ptys, coupled through the simulated leg; prints a rig file",
        add_help=False,
    )
    p.add_argument("rest", nargs=argparse.REMAINDER, help="options (--participant, --stimulator rehastim2|p24, ...)")
    _add_device_commands(sub)


def _add_device_commands(sub: Any) -> None:
    """``stim-check``, ``devices``."""
    p = sub.add_parser("stim-check", help="stimulate at a constant current and report what the device acknowledged")
    p.add_argument("--rig", required=True, help="rig file (only [stimulator] is needed)")
    p.add_argument("--participant", default="P1", help="whose hard current limit applies")
    p.add_argument("--current-mA", type=float, required=True, help="constant current [mA]")
    p.add_argument("--duration-s", type=float, default=2.0, help="how long [s] (default 2)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_cmd_stim_check)
    p = sub.add_parser("devices", help="list serial ports and visible LSL streams")
    p.add_argument("--lsl-timeout-s", type=float, default=1.0, help="how long to look for LSL streams [s]")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_cmd_devices)


def _add_reproduce_command(sub: Any) -> None:
    """``reproduce``."""
    p = sub.add_parser("reproduce", help="run the chapter's experiments and write report.md / report.html")
    p.add_argument("--out", default="results", help="output folder (default: results)")
    p.add_argument("--participants", default="P1,P2,P3", help="comma-separated participants (default P1,P2,P3)")
    p.add_argument("--iterations", type=int, default=5, help="NMPC gradient iterations per step (default 5)")
    p.add_argument("--seed", type=int, default=0, help="seed of the virtual participants")
    p.add_argument("--overwrite", action="store_true", help="allow a non-empty --out folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--observers",
        action="store_true",
        help="also compare the chapter's NMPC, the offset-free and fatigue-aware NMPC and the PID on the "
        "virtual participant over --seeds seeds, with the fatigue trade-off (a section after the "
        "chapter's; several minutes)",
    )
    p.add_argument("--seeds", type=int, default=10, help="with --observers: seeds 0..N-1 (default 10)")
    p.add_argument("--jobs", type=int, default=2, help="with --observers: worker processes (default 2)")
    p.set_defaults(func=_cmd_reproduce)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``fesmpc`` command.

    Parameters
    ----------
    argv : sequence of str, optional
        The arguments after the program name (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit code: 0 success, 2 bad input (an error fesmpc raises on purpose: a file, a setting, a path, an
        unreachable rig), 3 a session that stopped early or a device that failed, 130 Ctrl-C, 143 an emergency
        stop. Any other exception is a bug and propagates with its traceback.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["rig-sim"]:  # its own option parser (a separate program in spirit)
        from .runtime.rigsim import rig_sim_main

        return rig_sim_main(argv[1:])
    if argv[:1] == ["device-sim"]:
        from .devices.emulators.device_sim import device_sim_main

        return device_sim_main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args))
    except DeviceError as err:  # a device that failed (silent, refusing, unplugged): not the user's input
        print(f"fesmpc {args.command}: device error: {err}; stimulation is off", file=sys.stderr)
        return 3
    except FesmpcError as err:  # bad input or an unreachable rig: the message names the field or the path
        print(f"fesmpc {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"fesmpc {args.command}: interrupted; stimulation is off", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
