"""``fesmpc stim-check`` and ``fesmpc devices``: the lab's hardware, checked and listed."""

from __future__ import annotations

import argparse
from typing import Any

from ..devices.base import DeviceError
from ..extras import require
from .common import dump, quiet_device_libraries, say

__all__ = ["add_commands"]


def _stim_check(args: argparse.Namespace) -> int:
    from ..devices.rigfile import load_rig_file
    from ..devices.stimcheck import stim_check
    from ..model import load_participant

    rig, part = load_rig_file(args.rig), load_participant(args.participant)
    quiet_device_libraries()
    try:
        res = stim_check(rig, part, args.current_mA, args.duration_s)
    except DeviceError as err:  # silent or refusing device: not bad input, a failed check
        say("stim-check", str(err))
        if args.json:
            print(dump({"ok": False, "error": str(err)}))
        return 3
    print(dump(res.to_dict()) if args.json else res.message)
    if not res.ok:
        say("stim-check", res.message)
    return 0 if res.ok else 3


def _devices(args: argparse.Namespace) -> int:
    from ..devices.lsl import list_lsl_streams

    list_ports = require("serial.tools.list_ports", "hardware", "fesmpc devices")
    ports = [{"port": p.device, "description": p.description, "hwid": p.hwid} for p in list_ports.comports()]
    streams = list_lsl_streams(args.lsl_timeout_s)
    if args.json:
        print(dump({"serial_ports": ports, "lsl_streams": streams}))
    else:
        print("serial ports:" + ("" if ports else " none"))
        for p in ports:
            print(f"  {p['port']:<20} {p['description']} ({p['hwid']})")
        print("LSL streams:" + ("" if streams else " none"))
        for st in streams:
            print("  " + ", ".join(f"{k}={v}" for k, v in st.items()))
    return 0


def add_commands(sub: Any) -> None:
    """``stim-check``, ``devices``.

    Parameters
    ----------
    sub : argparse subparsers
        The top parser's subcommands.
    """
    p = sub.add_parser("stim-check", help="stimulate at a constant current and report what the device acknowledged")
    p.add_argument("--rig", required=True, help="rig file (only [stimulator] is needed)")
    p.add_argument("--participant", default="P1", help="whose hard current limit applies")
    p.add_argument("--current-mA", type=float, required=True, help="constant current [mA]")
    p.add_argument("--duration-s", type=float, default=2.0, help="how long [s] (default 2)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_stim_check)
    p = sub.add_parser("devices", help="list serial ports and visible LSL streams")
    p.add_argument("--lsl-timeout-s", type=float, default=1.0, help="how long to look for LSL streams [s]")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_devices)
