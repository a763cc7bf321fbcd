"""The compiled kernels are generated from the one symbolic definition."""

import numpy as np
import pytest
import sympy as sp

from fesmpc.model import SIGMOID, KneeModel, MuscleModel, check_derivative
from fesmpc.model.codegen import GENERATED_HILL_PATH, generate_source
from fesmpc.model.symbolic import HILL, knee_dynamics


def test_committed_hill_kernels_are_up_to_date():
    assert GENERATED_HILL_PATH.read_text() == generate_source(HILL), (
        "src/fesmpc/model/_kernels_hill.py is stale: run `python -m fesmpc.model.codegen`"
    )


def test_kernels_equal_symbolic_model(p1, rng):
    model = KneeModel(p1.params.with_load(3.0), tau_d=2.0)
    sm = knee_dynamics(HILL)
    f = sp.lambdify((*sm.states, sm.u, *sm.params), list(sm.f), "math")
    for _ in range(10):
        x, u = rng.uniform([0, -2, 0], [1.6, 2, 1]), rng.uniform()
        assert np.allclose(model.rhs(x, u), f(*x, u, *model.p), rtol=1e-13, atol=1e-12)


def test_user_muscle_model_gets_derived_jacobians(p1, tmp_path, monkeypatch, rng):
    """A researcher writes only the torque; rhs, Jacobians and equilibria follow."""
    monkeypatch.setenv("FESMPC_CACHE_DIR", str(tmp_path))
    model = KneeModel(p1.params, SIGMOID, extra={"s_k": 6.0, "s_a": 0.4})
    for _ in range(10):
        x, u = rng.uniform([0, -2, 0], [1.6, 2, 1]), rng.uniform()
        A, B = model.jacobians(x, u)
        assert check_derivative(lambda z: model.rhs(z[:3], z[3]), np.column_stack([A, B]), np.r_[x, u]).ok(1e-6)
    a, _ = model.equilibrium(np.deg2rad(40))
    assert 0 < a < 1
    assert abs(model.rhs(np.array([np.deg2rad(40), 0, a]), a)[1]) < 1e-9
    assert list(tmp_path.glob("fesmpc_kernels_sigmoid_*.py"))


def test_user_muscle_needs_its_parameters(p1):
    with pytest.raises(ValueError, match=r"needs extra parameters \['s_a', 's_k'\]; missing \['s_a'\]"):
        KneeModel(p1.params, SIGMOID, extra={"s_k": 6.0})


def test_muscle_name_validated(p1):
    bad = MuscleModel("Bad Name!", HILL.torque)
    with pytest.raises(ValueError, match="MuscleModel.name"):
        KneeModel(p1.params, bad)


def test_generated_tanh_matches_libm():
    import math

    from fesmpc.model._kernels_hill import _tanh

    xs = np.r_[0.0, np.logspace(-300, 3, 4000), -np.logspace(-300, 3, 4000), np.linspace(-5, 5, 2001)]
    for x in xs:
        want = math.tanh(x)
        assert abs(_tanh(x) - want) <= 4e-16 * max(abs(want), 1e-300), x
