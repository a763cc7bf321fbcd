"""Every public function and class documents each of its parameters (python-control's docstrings_test)."""

import enum
import importlib
import inspect
import pkgutil
import re

import pytest

import fesmpc


def _modules() -> list[str]:
    """Every public module of the package (none of whose dotted parts starts with ``_``: the compiled kernels
    and the version are private), found by walking the package, so a new module cannot be left out."""
    found = [m.name for m in pkgutil.walk_packages(fesmpc.__path__, "fesmpc.")]
    return sorted(n for n in found if not any(part.startswith("_") for part in n.split(".")))


MODULES = _modules()


def test_discovery_finds_every_layer():
    for expected in (
        "fesmpc.cli",
        "fesmpc.bench",
        "fesmpc.runtime.udp",
        "fesmpc.workflows.reproduce",
        "fesmpc.control.constant",
        "fesmpc.results.metrics",
        "fesmpc.plant.leg",
    ):
        assert expected in MODULES


@pytest.mark.parametrize("name", MODULES)
def test_module_declares_its_public_names(name):
    mod = importlib.import_module(name)
    assert (mod.__doc__ or "").strip(), f"{name} has no module docstring"
    assert hasattr(mod, "__all__"), f"{name} has no __all__"
    for attr in mod.__all__:
        assert hasattr(mod, attr), f"{name}.__all__ names {attr!r}, which the module does not define"


def _public():
    for name in MODULES:
        mod = importlib.import_module(name)
        for attr in getattr(mod, "__all__", []):
            obj = getattr(mod, attr)
            if inspect.isclass(obj) or inspect.isfunction(obj):
                yield f"{name}.{attr}", obj


@pytest.mark.parametrize("qualname, obj", list(_public()), ids=lambda v: v if isinstance(v, str) else "")
def test_parameters_are_documented(qualname, obj):
    if inspect.isclass(obj):
        if issubclass(obj, (Exception, enum.Enum)):
            return
        fn, doc = obj.__init__, (obj.__doc__ or "") + (obj.__init__.__doc__ or "")
        if fn is object.__init__:
            return
    else:
        fn, doc = obj, obj.__doc__ or ""
    assert doc.strip(), f"{qualname} has no docstring"
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return
    missing = [
        p
        for p in params
        if p not in ("self", "cls", "args", "kwargs")
        and not re.search(rf"(^|[\s,`]){re.escape(p)}([\s,:`]|$)", doc, re.MULTILINE)
    ]
    assert not missing, f"{qualname}: parameters not documented: {missing}"
