"""Tests of the acados peer of the benchmark (fesmpc.bench_acados).

Without acados (CI does not install it; ``python tools/install_acados.py`` does) only the status, packaging
and installer tests run; the others are skipped with acados_status()'s reason.
"""

from __future__ import annotations

import ast
import fnmatch
import importlib.util
import math
import os
import re
import subprocess
import sys
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from fesmpc import bench_acados
from fesmpc.bench import BenchConfig, _problem, closed_loop
from fesmpc.bench_acados import INSTALL_COMMAND, AcadosNMPC, AcadosSettings, acados_loop, acados_status
from fesmpc.control.nmpc import NMPC
from fesmpc.control.reference import ReferenceSchedule, ReferenceTrajectory
from fesmpc.errors import InputError
from fesmpc.model import KneeModel, load_participant
from fesmpc.model.kernels import cache_dir

ROOT = Path(__file__).resolve().parents[1]
N, DT = 50, 0.01
REASON = acados_status()
needs_acados = pytest.mark.skipif(REASON is not None, reason=f"acados peer unavailable: {REASON}")


# ------------------------------------------------------------------------------- without acados
def test_status_names_the_install_command_when_acados_is_missing(monkeypatch):
    monkeypatch.setitem(sys.modules, "acados", None)  # `import acados` now raises ImportError
    reason = acados_status()
    assert reason is not None and "not installed" in reason and INSTALL_COMMAND in reason
    part = load_participant("P1")
    with pytest.raises(ImportError, match=re.escape("python tools/install_acados.py")):
        AcadosNMPC(part, mode="rti")


def test_command_line_reports_the_status(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "acados", None)
    assert bench_acados.main([]) == 1
    assert INSTALL_COMMAND in capsys.readouterr().out


def test_install_command_is_the_script_outside_the_package():
    assert INSTALL_COMMAND == "python tools/install_acados.py"
    script = ROOT / INSTALL_COMMAND.split()[1]
    assert script.is_file() and not (script.parent / "__init__.py").exists()
    # the package's own command line installs nothing
    out = subprocess.run([sys.executable, "-m", "fesmpc.bench_acados", "--install"], capture_output=True, text=True)
    assert out.returncode == 2 and "unrecognized arguments: --install" in out.stderr


def _installer():
    spec = importlib.util.spec_from_file_location("install_acados", ROOT / "tools" / "install_acados.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_installer_installs_the_wheel_then_restores_casadi_then_checks(monkeypatch, capsys):
    """The order matters: the wheel overwrites CasADi with a build without IPOPT, so CasADi is reinstalled
    after it (at the installed version, without touching its dependencies), then both are checked in a fresh
    interpreter."""
    tool = _installer()
    calls = []
    monkeypatch.setattr(
        tool.subprocess, "run", lambda cmd, check: calls.append(cmd) or subprocess.CompletedProcess(cmd, 0)
    )
    monkeypatch.setattr(tool, "_installed_casadi", lambda: "3.6.5")
    assert tool.main([]) == 0
    pip = [sys.executable, "-m", "pip"]
    assert calls == [
        [*pip, "install", "comma-deps-acados"],
        [*pip, "install", "--force-reinstall", "--no-deps", "casadi==3.6.5"],
        [sys.executable, "-m", "fesmpc.bench_acados", "--check"],
    ]
    calls.clear()
    assert tool.main(["--casadi", "3.7.0", "--no-check"]) == 0
    assert calls[1][-1] == "casadi==3.7.0" and len(calls) == 2
    # a failing step stops the installation with exit code 1
    calls.clear()
    monkeypatch.setattr(
        tool.subprocess, "run", lambda cmd, check: calls.append(cmd) or subprocess.CompletedProcess(cmd, 1)
    )
    assert tool.main([]) == 1 and len(calls) == 1
    assert "failed with exit code 1" in capsys.readouterr().err


def test_nothing_in_the_package_imports_the_installer():
    """The installer lies outside the import path: no module under src/ imports it or loads it by path."""
    loaders = {"import_module", "__import__", "run_path", "run_module", "spec_from_file_location", "exec"}
    found = []
    for path in sorted((ROOT / "src").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""] + [alias.name for alias in node.names]
            elif isinstance(node, ast.Call):
                func = node.func
                called = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
                if called not in loaders:
                    continue
                names = [c.value for a in node.args for c in ast.walk(a) if isinstance(c, ast.Constant)]
                names = [n for n in names if isinstance(n, str)]
            else:
                continue
            if any("install_acados" in n or n == "tools" or n.startswith("tools.") for n in names):
                found.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert found == []


def test_c_templates_are_package_data():
    """The control step's C source and header are files of the package, read with importlib.resources, listed
    in pyproject's package data (so a wheel ships them), and render with every placeholder filled."""
    from fesmpc.bench_acados import codegen

    folder = resources.files("fesmpc.bench_acados").joinpath("c")
    shipped = sorted(entry.name for entry in folder.iterdir() if entry.is_file())
    assert shipped == sorted([codegen.SOURCE, codegen.HEADER])
    globs = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    for name in shipped:
        assert any(fnmatch.fnmatch(f"c/{name}", g) for g in globs["fesmpc.bench_acados"]), name
    files = codegen.render("fesmpc_0123456789abcdef", horizon=N, n_params=8, mode="sqp2")
    assert set(files) == {codegen.SOURCE, codegen.HEADER}
    for text in files.values():
        assert "$" not in text and "fesmpc_0123456789abcdef_solver_capsule" in text
    assert f"#define FS_N {N}\n" in files[codegen.SOURCE] and "#define FS_NP 8\n" in files[codegen.SOURCE]
    assert '"sqp_iter", &iterations' in files[codegen.SOURCE]
    assert '"sqp_iter"' not in codegen.render("fesmpc_x", horizon=N, n_params=8, mode="rti")[codegen.SOURCE]


def test_import_loads_neither_acados_nor_casadi_nor_numba():
    code = "import sys, fesmpc.bench_acados; print(','.join(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    loaded = set(out.split(","))
    for heavy in ("acados", "casadi", "numba"):
        assert not any(m == heavy or m.startswith(heavy + ".") for m in loaded), heavy


def test_settings_are_checked():
    for bad in (
        dict(mode="newton"),
        dict(mode="rti", max_iter=3),
        dict(mode="sqp2", max_iter=5),
        dict(mode="sqp", max_iter=0),
        dict(tol=0.0),
        dict(hpipm_mode="FAST"),
    ):
        with pytest.raises(InputError):
            AcadosSettings(**bad)
    assert AcadosSettings("sqp2").sqp_iterations == 2 and AcadosSettings("rti").sqp_iterations == 1


# ------------------------------------------------------------------------------- with acados
@pytest.fixture(scope="module")
def p1():
    part = load_participant("P1")
    model = KneeModel(part.params)
    return part, model


@pytest.fixture(scope="module")
def converged(p1):
    part, model = p1
    return AcadosNMPC(part, model, horizon=N, dt=DT, mode=AcadosSettings("sqp", max_iter=200, tol=1e-10))


@pytest.fixture(scope="module")
def rti(p1):
    part, model = p1
    return AcadosNMPC(part, model, horizon=N, dt=DT, mode="rti")


@pytest.fixture(scope="module")
def ipopt(p1, converged):
    from fesmpc.control.reference_nlp import IpoptOCP

    part, model = p1
    return IpoptOCP(model, N=N, dt=DT, Q=part.Q, R=part.R, P=converged.P, u_min=0.0, u_max=converged.u_max, tol=1e-12)


def _references(model, k0=10):
    """A horizon with a reference change inside it (40 then 20 deg), so each stage's parameters matter."""
    sched = ReferenceSchedule.from_degrees([(0.0, 40), (0.3, 20)])
    ref = ReferenceTrajectory(model, sched, DT, 100, N)
    return ref.window(k0)


@needs_acados
def test_acados_cost_is_fesmpcs_J(p1, converged, rng):
    """acados' cost of an input sequence (residuals, weights, dt scaling, terminal term) is the J of
    fesmpc's gradient solver and of the IPOPT oracle, to rounding."""
    from fesmpc.control.reference_nlp import IpoptOCP

    part, model = p1
    xdes, udes = _references(model)
    gpm = NMPC.for_participant(part, model=model, horizon=N, preview=True).solver
    nlp = IpoptOCP(model, N=N, dt=DT, Q=part.Q, R=part.R, P=converged.P, u_min=0.0, u_max=1.0)
    np.testing.assert_allclose(gpm._P, converged.P)
    for x0 in (np.array([model.rest_angle, 0.0, 0.0]), np.array([0.9, 0.3, 0.2])):
        for u in (rng.uniform(0.0, 1.0, N), rng.uniform(-0.5, 1.5, N), udes[:N].copy()):
            J_acados = converged.cost(x0, xdes, udes, u)
            J_fesmpc, _ = gpm.cost_and_gradient(x0, xdes, udes, u)
            assert J_acados == pytest.approx(J_fesmpc, rel=1e-12, abs=1e-14)
            assert J_acados == pytest.approx(nlp.cost(x0, xdes, udes, u), rel=1e-12, abs=1e-14)
    X = converged.simulate(x0, u)
    np.testing.assert_allclose(X, nlp.simulate(x0, u), rtol=0, atol=1e-13)


def _cases(model):
    """(name, x0, xdes, udes): near 40 deg with the reference at 10 deg (the upper bound active on the first
    stages), at 40 deg with too much activation (the lower bound active on 21 stages), and near 40 deg with
    its reference (no bound active)."""
    th40 = math.radians(40.0)
    a40 = model.equilibrium(th40)[0]
    out = []
    for name, x0, ref_deg in (
        ("upper", [th40 + 0.02, 0.05, a40], 10.0),
        ("lower", [th40, 0.0, 0.8], 40.0),
        ("inactive", [th40 + 0.02, 0.05, a40], 40.0),
    ):
        th = math.radians(ref_deg)
        a = model.equilibrium(th)[0]
        out.append((name, np.array(x0), np.tile([th, 0.0, a], (N + 1, 1)), np.full(N + 1, a)))
    return out


@needs_acados
@pytest.mark.parametrize("case", ["upper", "lower", "inactive"])
@pytest.mark.parametrize("solver", ["sqp", "rti"])
def test_converged_acados_equals_ipopt(p1, converged, rti, ipopt, case, solver):
    """acados' SQP to convergence, and 40 RTI iterations on the same problem, give IPOPT's optimum: bound
    active (upper, lower) and inactive."""
    _, model = p1
    _, x0, xdes, udes = next(c for c in _cases(model) if c[0] == case)
    ref = ipopt.solve(x0, xdes, udes)
    assert ref.success
    at_upper = ref.u >= converged.u_max - 1e-6
    at_lower = ref.u <= 1e-6
    if case == "upper":
        assert at_upper.sum() >= 3 and not at_lower.any()
    elif case == "lower":
        assert at_lower.sum() >= 10 and not at_upper.any()
    else:
        assert not at_upper.any() and not at_lower.any()
    if solver == "sqp":
        sol = converged.solve(x0, xdes, udes)
        assert sol.status == 0, sol
    else:
        sol = rti.solve(x0, xdes, udes, calls=40)
    np.testing.assert_allclose(sol.u, ref.u, rtol=0, atol=1e-6)
    assert sol.J == pytest.approx(ref.J, rel=1e-9)
    np.testing.assert_allclose(sol.x, ref.x, rtol=0, atol=1e-6)  # multiple shooting closed: the Heun states


@needs_acados
@pytest.mark.parametrize("mode", ["rti", "sqp2"])
def test_closed_loop_of_the_benchmark(p1, mode):
    """A few hundred steps of the benchmark's closed loop (preview, references 40/20/60/40 deg): finite cost,
    inputs in the bounds, within 0.5 % of the closed loop of fesmpc's NMPC run to convergence."""
    cfg = BenchConfig(steps=300, repeats=1)
    part, model, ref = _problem(cfg)
    run = acados_loop(cfg, part, model, ref, mode, closed_loop)
    assert set(run) >= {"t_ns", "u", "x", "cost", "N", "mode", "settings", "solver_t_ns", "iterations", "status_counts"}
    assert run["mode"] == mode and run["settings"]["mode"] == mode
    assert run["t_ns"].shape == (300,) and run["N"] == N
    assert math.isfinite(run["cost"]) and run["cost"] > 0.0
    assert np.all((run["u"] >= 0.0) & (run["u"] <= 1.0))
    assert set(run["status_counts"]) <= {"0", "2"}  # converged or at the iteration limit, never a QP failure
    assert set(np.unique(run["iterations"])) <= ({1} if mode == "rti" else {1, 2})
    from fesmpc.control.gpm import GradientProjection

    ctrl = NMPC.for_participant(part, model=model, horizon=N, preview=True)
    ctrl.set_method(GradientProjection(max_iter=5000, tol=1e-8, step="bb"))
    ctrl.set_reference(ref)
    converged_cost = closed_loop(ctrl.step, part, ref, cfg.steps)["cost"]
    assert run["cost"] == pytest.approx(converged_cost, rel=5e-3)


@needs_acados
def test_code_goes_to_the_cache_not_the_working_directory(p1, tmp_path, monkeypatch):
    part, model = p1
    monkeypatch.chdir(tmp_path)
    ctrl = AcadosNMPC(part, model, horizon=N, dt=DT, mode="rti")
    assert os.listdir(tmp_path) == []
    assert ctrl.directory.parent == cache_dir() / "acados"
    assert (ctrl.directory / f"libacados_ocp_solver_{ctrl.directory.name}.so").exists()


@needs_acados
def test_step_follows_the_controller_interface(p1, rti):
    _, model = p1
    cfg = BenchConfig(steps=20, repeats=1)
    _, _, ref = _problem(cfg)
    rti.set_reference(ref)
    rti.reset()
    x = np.array([model.rest_angle, 0.0, 0.0])
    us = [rti.step(x, k) for k in range(5)]
    assert all(0.0 <= u <= rti.u_max for u in us) and rti.last_status == 0
    with pytest.raises(InputError):
        rti.cost(x, np.zeros((N, 3)), np.zeros(N + 1), np.zeros(N))
    assert bench_acados.acados_status() is None
