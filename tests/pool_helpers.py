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
