"""Loading compiled kernel modules for a muscle model, and binding other kernel modules to them.

numba resolves a kernel's global functions at compile time and caches compiled code per source file, so a
kernel module that calls the model (the solver, the simulated leg) is bound to a muscle model by importing
that model's module at its top. For the built-in Hill model these are the package's own modules. For any
other :class:`~fesmpc.model.symbolic.MuscleModel`, :func:`load_kernels` writes the generated module into a
cache folder (``$FESMPC_CACHE_DIR``, default ``~/.cache/fesmpc``) keyed by a hash of its source, and
:func:`bind` writes a copy of the dependent module that imports it, so numba's on-disk cache works for both.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import os
import re
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from types import ModuleType

from ..errors import InputError
from .symbolic import HILL, MuscleModel

__all__ = ["load_kernels", "bind", "cache_dir"]

_MODEL_IMPORT = re.compile(r"^from fesmpc\.model\._kernels_hill import (.*)$", re.MULTILINE)
_NAME = re.compile(r"^[a-z_][a-z0-9_]*$")


def cache_dir() -> Path:
    """Folder for generated kernel modules of user muscle models."""
    root = os.environ.get("FESMPC_CACHE_DIR")
    return Path(root) if root else Path.home() / ".cache" / "fesmpc"


def _import_file(name: str, path: Path) -> ModuleType:
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def _from_import(module: str) -> Callable[[re.Match[str]], str]:
    """A substitution of ``from X import names`` lines that imports the same ``names`` from ``module``."""
    return lambda m: f"from {module} import {m.group(1)}"


def _write_once(path: Path, source: str) -> None:
    if path.exists() and path.read_text() == source:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(source)
    os.replace(tmp, path)


def load_kernels(muscle: MuscleModel = HILL, *, hybrid: bool = False) -> ModuleType:
    """Return the compiled kernel module (``rhs3``, ``rhs_jac3``, ``rhs4``, ...) of ``muscle``.

    Parameters
    ----------
    muscle : MuscleModel
        The muscle model.
    hybrid : bool
        The hybrid (FES + motor) module instead (``rhs4m``, ``rhs4ml``, ...; see
        :func:`fesmpc.model.codegen.generate_hybrid_source`).
    """
    if muscle is HILL:
        return importlib.import_module("fesmpc.model._kernels_hill" + ("_hybrid" if hybrid else ""))
    if not _NAME.match(muscle.name):
        raise InputError(f"MuscleModel.name must match [a-z_][a-z0-9_]*, got {muscle.name!r}")
    from .codegen import generate_hybrid_source, generate_source

    source = generate_hybrid_source(muscle) if hybrid else generate_source(muscle)
    digest = hashlib.sha256(source.encode()).hexdigest()[:12]
    name = f"fesmpc_kernels_{muscle.name}{'_hybrid' if hybrid else ''}_{digest}"
    path = cache_dir() / f"{name}.py"
    _write_once(path, source)
    return _import_file(name, path)


def bind(template: str, muscle: MuscleModel = HILL, *, imports: Mapping[str, str] | None = None) -> ModuleType:
    """Return kernel module ``template`` (a dotted name) with its model import bound to ``muscle``.

    Parameters
    ----------
    template : str
        Dotted name of a kernel module that imports ``fesmpc.model._kernels_hill`` (or one of ``imports``).
    muscle : MuscleModel
        The muscle model whose generated kernels it is to call.
    imports : mapping of str to str, optional
        Other kernel modules to swap: ``from KEY import ...`` becomes ``from VALUE import ...`` (e.g. the
        solver's iterations bound to the stages of another model, :func:`fesmpc.control.gpm.solver_kernels`).
    """
    imports = dict(imports or {})
    if muscle is HILL and not imports:
        return importlib.import_module(template)
    spec = importlib.util.find_spec(template)
    if spec is None or spec.origin is None:
        raise RuntimeError(f"kernel module {template} not found; cannot bind it")
    src_path = Path(spec.origin)
    source = src_path.read_text()
    original = source
    if muscle is not HILL and _MODEL_IMPORT.search(source):
        model_module = load_kernels(muscle)
        source = _MODEL_IMPORT.sub(_from_import(model_module.__name__), source)
    for old, new in imports.items():
        pattern = re.compile(rf"^from {re.escape(old)} import (.*)$", re.MULTILINE)
        if not pattern.search(source):
            raise RuntimeError(f"{template} does not import {old}; cannot bind it to {new}")
        source = pattern.sub(_from_import(new), source)
    if source == original:
        if muscle is not HILL:
            raise RuntimeError(f"{template} does not import fesmpc.model._kernels_hill; cannot bind it")
        return importlib.import_module(template)
    digest = hashlib.sha256(source.encode()).hexdigest()[:12]
    name = f"{template.replace('.', '_')}_{muscle.name}_{digest}"
    path = cache_dir() / f"{name}.py"
    _write_once(path, source)
    if str(path.parent) not in sys.path:
        sys.path.insert(0, str(path.parent))
    return _import_file(name, path)
