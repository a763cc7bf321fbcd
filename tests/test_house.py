"""The house rules that a reader of one file cannot see: sizes of modules and functions, and a test suite that
draws the same data in every process."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "fesmpc"

#: The longest module [lines] and function body [lines, from the line after ``def`` to its last line,
#: docstring included] the project allows (one concept per module, one step per function).
MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 80


def _sources() -> list[Path]:
    return sorted(SRC.rglob("*.py"))


def test_no_module_over_600_lines():
    long = {
        str(p.relative_to(ROOT)): n for p in _sources() if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES
    }
    assert not long, f"modules over {MAX_MODULE_LINES} lines: {long}"


def test_no_function_body_over_80_lines():
    long = {}
    for path in _sources():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                n = node.end_lineno - node.body[0].lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long[f"{path.relative_to(ROOT)}:{node.lineno} {node.name}"] = n
    assert not long, f"function bodies over {MAX_FUNCTION_LINES} lines: {long}"


def test_rng_fixture_draws_the_same_in_two_processes(tmp_path):
    """The ``rng`` fixture's seed does not depend on the process (``hash`` of a string is salted per process:
    ``PYTHONHASHSEED`` picks the salt)."""
    (tmp_path / "conftest.py").write_text((ROOT / "tests" / "conftest.py").read_text())
    (tmp_path / "test_draw.py").write_text("def test_draw(rng):\n    print('draw', rng.integers(2**62, size=3))\n")
    draws = []
    for salt in ("1", "2"):
        env = {**os.environ, "PYTHONHASHSEED": salt}
        out = subprocess.run(
            [sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider", "test_draw.py"],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
        )
        assert out.returncode == 0, out.stdout + out.stderr
        [line] = [ln for ln in out.stdout.splitlines() if ln.startswith("draw")]
        draws.append(line)
    assert draws[0] == draws[1]
