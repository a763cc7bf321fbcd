import copy
import signal
import zlib
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from fesmpc.experiments.run import RunConfig, run_protocol
from fesmpc.model import KneeModel, load_participant
from fesmpc.options import options_of
from fesmpc.results import TrialResult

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


# Modules whose tests keep real time (a 100 Hz session, an emulated device's watchdog, a deadline): with
# pytest-xdist they run one after another on one worker (xdist_group "realtime"), beside the other worker's
# computations, never two of them at once. A test elsewhere that keeps real time says so: @pytest.mark.realtime.
REALTIME_MODULES = frozenset(
    {
        "test_emulators",
        "test_encoder",
        "test_hardware_session",
        "test_identification_rig",
        "test_lsl",
        "test_lsl_outlet",
        "test_monitor",
        "test_nidaq",
        "test_priority",
        "test_rig_faults",
        "test_runtime",
        "test_sciencemode2",
        "test_sciencemode4",
        "test_stim_check",
        "test_stimulator_io",
        "test_udp",
        "test_udp_motor",
    }
)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.module.__name__ in REALTIME_MODULES or item.get_closest_marker("realtime") is not None:
            item.add_marker(pytest.mark.xdist_group("realtime"))


def pytest_configure(config):
    config.addinivalue_line("markers", "realtime: the test keeps real time (run on the real-time worker)")
    if not config.pluginmanager.hasplugin("xdist"):  # -p no:xdist: the group marks are only labels then
        config.addinivalue_line("markers", "xdist_group(name): tests that pytest-xdist runs on one worker")
    # A process started in the background by a non-interactive shell inherits SIGINT ignored, and so would every
    # child a test starts: a session told Ctrl-C by a test would never see it. Python's own handler here makes
    # the children start with the default disposition (a handler is reset at exec, an ignored signal is not).
    signal.signal(signal.SIGINT, signal.default_int_handler)


def stable_seed(nodeid: str) -> int:
    """The seed of a test's ``rng``: CRC-32 of its node id (``hash`` is salted per process, so it would draw
    other data on every run)."""
    return zlib.crc32(nodeid.encode("utf-8"))


@pytest.fixture
def rng(request):
    # locally seeded per test (deterministic, independent of test order and of the process)
    return np.random.default_rng(stable_seed(request.node.nodeid))


@pytest.fixture(scope="session")
def shared_run() -> Callable[..., TrialResult]:
    """:func:`~fesmpc.experiments.run.run_protocol`, run once per session for each set of arguments.

    The simulations are deterministic (fixed step, fixed iteration count, seeded virtual participants, no
    wall-clock in the loop), so a second run with the same arguments gives the same bits: tests that only
    assert on a trial's result share one run (each gets its own deep copy, free to modify). The arguments are
    keyed by the :class:`~fesmpc.experiments.config.RunConfig` they make (every option, defaults filled in),
    so ``("regulation", "P1")`` and ``("regulation", "P1", plant="exact", seed=0)`` are one trial; protocols
    and participants are named (built-in names or paths). Not for a test that checks that two runs agree: that
    one must run twice.
    """
    runs: dict[tuple[tuple[str, Any], ...], TrialResult] = {}

    def run(protocol: str, participant: str, **options: Any) -> TrialResult:
        cfg = RunConfig(protocol=protocol, participant=participant, **options)
        key = tuple((f.name, getattr(cfg, f.name)) for f, _ in options_of(cfg))
        for name, value in key:
            if not isinstance(value, (str, int, float, bool, type(None))):
                raise TypeError(f"shared_run keys on named arguments only; {name} is a {type(value).__name__}")
        if key not in runs:
            runs[key] = run_protocol(protocol, participant, **options)
        return copy.deepcopy(runs[key])

    return run
