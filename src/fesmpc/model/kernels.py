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


def _write_once(path: Path, source: str) -> None:
    if path.exists() and path.read_text() == source:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(source)
    os.replace(tmp, path)


def load_kernels(muscle: MuscleModel = HILL) -> ModuleType:
    """Return the compiled kernel module (``rhs3``, ``rhs_jac3``, ``rhs4``, ...) of ``muscle``."""
    if muscle is HILL:
        return importlib.import_module("fesmpc.model._kernels_hill")
    if not _NAME.match(muscle.name):
        raise InputError(f"MuscleModel.name must match [a-z_][a-z0-9_]*, got {muscle.name!r}")
    from .codegen import generate_source

    source = generate_source(muscle)
    digest = hashlib.sha256(source.encode()).hexdigest()[:12]
    name = f"fesmpc_kernels_{muscle.name}_{digest}"
    path = cache_dir() / f"{name}.py"
    _write_once(path, source)
    return _import_file(name, path)


def bind(template: str, muscle: MuscleModel = HILL) -> ModuleType:
    """Return kernel module ``template`` (a dotted name) with its model import bound to ``muscle``."""
    if muscle is HILL:
        return importlib.import_module(template)
    model_module = load_kernels(muscle)
    src_path = Path(importlib.util.find_spec(template).origin)  # type: ignore[union-attr, arg-type]
    source = src_path.read_text()
    if not _MODEL_IMPORT.search(source):
        raise RuntimeError(f"{template} does not import fesmpc.model._kernels_hill; cannot bind it")
    source = _MODEL_IMPORT.sub(lambda m: f"from {model_module.__name__} import {m.group(1)}", source)
    digest = hashlib.sha256(source.encode()).hexdigest()[:12]
    name = f"{template.replace('.', '_')}_{muscle.name}_{digest}"
    path = cache_dir() / f"{name}.py"
    _write_once(path, source)
    if str(path.parent) not in sys.path:
        sys.path.insert(0, str(path.parent))
    return _import_file(name, path)
