"""Debian's chromium for the tests that open pages in a real browser (Playwright drives it; its own browser
download is not used)."""

from __future__ import annotations

import os
import shutil

__all__ = ["CHROMIUM", "CHROMIUM_ARGS"]

#: The browser's executable, or None where it is not installed (``apt-get install chromium``; .ci/run does).
CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if os.path.exists("/usr/bin/chromium") else None)
#: As root in a container, without a GPU; without the background-networking flags, chromium's own calls home
#: are refused by a closed network, many at a time.
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
