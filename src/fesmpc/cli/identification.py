"""``fesmpc collect-id`` and ``fesmpc identify``: a new participant's battery, and its fit."""

from __future__ import annotations

import argparse
from typing import Any

from ..experiments.config import RunConfig
from ..runtime.rig_choice import RigFileChoice
from .common import add_options, config_from, dump, quiet_device_libraries, report_compilation
from .operator import TerminalOperator

__all__ = ["add_commands"]

#: The trial options ``collect-id`` offers (the battery's participant, leg or rig, seed and sensors).
_BATTERY_FIELDS = (
    "participant",
    "plant",
    "plant_participant",
    "rig",
    "seed",
    "encoder_counts",
    "torque_noise_Nm",
    "realtime",
)


def _collect_id(args: argparse.Namespace) -> int:
    from ..experiments.idprotocols import TESTS
    from ..identification.battery import collect
    from ..results import TrialResult

    asked = dict.fromkeys(args.tests.split(",") if args.tests else TESTS)  # in order, each once
    tests = [t for t in asked if not (args.skip_fatigue and t == "fatigue")]
    cfg = config_from(args, RunConfig, args.battery_fields)
    if isinstance(cfg.rig_choice, RigFileChoice):
        quiet_device_libraries()

    def report(test: str, result: TrialResult) -> None:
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
        operator=TerminalOperator() if cfg.on_rig else None,
        progress=report,
    )
    print(
        f"battery written to {args.out} ({len(results)} tests); fit it with: fesmpc identify {args.out} --out FILE.toml"
    )
    report_compilation()
    done = all(r.metadata.get("stop_reason", "completed") == "completed" for r in results.values())
    return 0 if done and len(results) == len(tests) else 3


def _identify(args: argparse.Namespace) -> int:
    from ..identification.anthropometry import segment_inputs
    from ..workflows.identify import IdentifyConfig, run_identify

    segment = segment_inputs(args.mass_kg, args.com_m, args.inertia_kgm2, args.body_mass_kg, args.shank_length_m)
    cfg = IdentifyConfig(
        data=args.data,
        out=args.out,
        report=args.report,
        segment=segment,
        template=args.template,
        name=args.name,
        closed_loop=not args.no_closed_loop,
        overwrite=args.overwrite,
    )
    o = run_identify(cfg, progress=not args.json)
    r = o.result
    if args.json:
        print(
            dump(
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
    report_compilation()
    return 0


def add_commands(sub: Any) -> None:
    """``collect-id``, ``identify``.

    Parameters
    ----------
    sub : argparse subparsers
        The top parser's subcommands.
    """
    p = sub.add_parser(
        "collect-id",
        help="run the identification battery (pendulum, recruitment, force-angle, "
        "activation, dynamic, fatigue) and save every test",
    )
    fields = add_options(p, RunConfig, _BATTERY_FIELDS)
    p.add_argument("--tests", default=None, help="comma-separated subset of the tests (default: all six)")
    p.add_argument("--skip-fatigue", action="store_true", help="leave the (optional) fatigue test out")
    p.add_argument("--rest-s", type=float, default=60.0, help="rest between tests on a rig [s] (default 60)")
    p.add_argument("--out", required=True, help="battery folder (one sub-folder per test)")
    p.add_argument("--overwrite", action="store_true", help="allow a non-empty --out folder")
    p.set_defaults(func=_collect_id, battery_fields=fields)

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
    p.set_defaults(func=_identify)
