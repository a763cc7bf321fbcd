"""Every public function and class documents each of its parameters (python-control's docstrings_test)."""

import enum
import importlib
import inspect
import re

import pytest

MODULES = [
    "fesmpc.model.params", "fesmpc.model.knee", "fesmpc.model.check", "fesmpc.model.participants",
    "fesmpc.model.symbolic", "fesmpc.control.ocp", "fesmpc.control.gpm", "fesmpc.control.nmpc",
    "fesmpc.control.lqr", "fesmpc.control.pid", "fesmpc.control.reference", "fesmpc.estimation", "fesmpc.plant",
    "fesmpc.runtime.clock", "fesmpc.runtime.safety", "fesmpc.runtime.loop", "fesmpc.runtime.log",
    "fesmpc.experiments.run", "fesmpc.experiments.protocols", "fesmpc.analysis.metrics", "fesmpc.results",
]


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
    missing = [p for p in params if p not in ("self", "cls", "args", "kwargs")
               and not re.search(rf"(^|[\s,`]){re.escape(p)}([\s,:`]|$)", doc, re.MULTILINE)]
    assert not missing, f"{qualname}: parameters not documented: {missing}"
