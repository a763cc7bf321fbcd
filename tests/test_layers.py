"""The package's layers run one way (docs/architecture.md), checked by import-linter on the real tree."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _contract() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"][0]


def test_no_module_imports_upward():
    code = (
        "import sys; from importlinter.cli import lint_imports; "
        f"sys.exit(lint_imports(config_filename={str(ROOT / 'pyproject.toml')!r}, no_cache=True, no_logo=True))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "1 kept, 0 broken" in out.stdout


def test_architecture_document_lists_the_enforced_layers():
    """The layer table of docs/architecture.md names the contract's layers, top to bottom."""
    doc = (ROOT / "docs" / "architecture.md").read_text()
    table = doc.split("## Layers", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in table.splitlines() if line.startswith("| `")]
    documented = [sorted(re.findall(r"`([\w.]+)`", row.split("|")[1])) for row in rows]
    enforced = [sorted(part.strip() for part in layer.split("|")) for layer in _contract()["layers"]]
    assert documented == enforced


def test_analysis_loads_no_controller_or_loop():
    """``import fesmpc.analysis`` (figures and reports) does not import the NMPC, the plant or the loop."""
    code = (
        "import sys, fesmpc.analysis; "
        "print(','.join(sorted(m for m in sys.modules if m.startswith(('fesmpc.', 'numba')))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    loaded = set(out.split(","))
    for forbidden in ("fesmpc.control", "fesmpc.plant", "fesmpc.runtime", "fesmpc.experiments.run"):
        assert not any(m == forbidden or m.startswith(forbidden + ".") for m in loaded), (forbidden, loaded)
    assert "numba" not in loaded
