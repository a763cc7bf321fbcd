import numpy as np
import pytest

from fesmpc.model import KneeModel, load_participant

PARTICIPANTS = ("P1", "P2", "P3")


@pytest.fixture(params=PARTICIPANTS)
def participant(request):
    return load_participant(request.param)


@pytest.fixture
def p1():
    return load_participant("P1")


@pytest.fixture
def model_p1(p1):
    return KneeModel(p1.params)


@pytest.fixture
def rng(request):
    # locally seeded per test (deterministic, independent of test order)
    seed = abs(hash(request.node.nodeid)) % (2**32)
    return np.random.default_rng(seed)
