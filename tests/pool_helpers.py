"""Functions the timed pool's tests run in spawned worker processes (importable by module name)."""

from __future__ import annotations

import os
import time
from typing import Any


def nap(payload: dict[str, Any]) -> dict[str, Any]:
    """Sleep ``payload["sleep"]`` seconds, or end the process with ``payload["exit"]``; return who ran it."""
    if "exit" in payload:
        os._exit(payload["exit"])
    time.sleep(payload["sleep"])
    return {"key": payload["key"], "pid": os.getpid()}


def reply_then_die(payload: dict[str, Any]) -> dict[str, Any]:
    """Return a row, and end the process shortly after (as a worker killed right after its answer)."""
    import threading

    if payload.get("die"):
        threading.Timer(0.2, os._exit, args=(0,)).start()
    return {"key": payload["key"]}
