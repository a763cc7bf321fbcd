"""``fesmpc collect-id``: the identification battery, run in order with rests, every trial saved.

The six tests are the built-in protocols ``id-pendulum``, ``id-recruitment``, ``id-force-angle``,
``id-activation``, ``id-dynamic`` and (optional in a session) ``id-fatigue``; each is saved in the format of
``fesmpc run --out`` under ``OUT/<test>/``. On the simulated leg every test starts on a rested leg (a full
recovery between tests); on a rig the battery waits ``rest_s`` between tests and asks the experimenter to set
the arm up before each phase.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path

from ..errors import InputError
from ..experiments.config import RunConfig
from ..experiments.idprotocols import TESTS, IdentificationProtocol
from ..experiments.idrun import check_identification, run_identification
from ..experiments.operator import Operator, top_currents
from ..experiments.protocols import load_protocol
from ..model import Participant, load_participant
from ..results import TrialResult, check_output_dir, prepare_output_dir

__all__ = ["BATTERY", "collect"]

#: Built-in protocol of each test, in the battery's order.
BATTERY: dict[str, str] = {
    "pendulum": "id-pendulum",
    "recruitment": "id-recruitment",
    "force_angle": "id-force-angle",
    "activation": "id-activation",
    "dynamic": "id-dynamic",
    "fatigue": "id-fatigue",
}


def _test_protocol(test: str) -> IdentificationProtocol:
    """The built-in protocol of identification test ``test`` (a key of :data:`BATTERY`)."""
    proto = load_protocol(BATTERY[test])
    if not isinstance(proto, IdentificationProtocol):  # every built-in id-* file names its test
        raise TypeError(f"built-in protocol {BATTERY[test]!r} is not an identification test")
    return proto


def collect(
    cfg: RunConfig,
    out: str | Path,
    *,
    tests: Sequence[str] = TESTS,
    rest_s: float = 60.0,
    operator: Operator | None = None,
    overwrite: bool = False,
    progress: Callable[[str, TrialResult], None] | None = None,
    sleep: Callable[[float], None] = time.sleep,
) -> dict[str, TrialResult]:
    """Run the battery and save every test under ``out/<test>/``.

    Parameters
    ----------
    cfg : RunConfig
        Participant, plant (or rig), seed, sensor noise; its ``protocol`` is ignored.
    out : str or Path
        Battery folder (created; an existing non-empty one is refused unless ``overwrite``).
    tests : sequence of str
        Which tests, in the battery's order (default all six).
    rest_s : float
        Rest between tests on a rig [s] (on the simulated leg each test starts rested).
    operator : Operator, optional
        On a rig: confirms the largest current of all the tests once, after every check, then sets the arm up
        before each phase (see :mod:`~fesmpc.experiments.operator`).
    overwrite : bool
        Allow a non-empty ``out``.
    progress : callable, optional
        Called as ``progress(test, result)`` after each test.
    sleep : callable
        How to wait the rests (tests pass a fake).
    """
    unknown = [t for t in tests if t not in TESTS]
    if unknown:
        raise InputError(f"unknown identification test(s) {', '.join(unknown)} (allowed: {', '.join(TESTS)})")
    if not 0 <= rest_s <= 3600:
        raise InputError(f"`rest_s` must be in [0, 3600] s, got {rest_s!r}")
    part = cfg.participant if isinstance(cfg.participant, Participant) else load_participant(cfg.participant)
    order = [t for t in TESTS if t in tests]
    protocols = {t: _test_protocol(t) for t in order}
    # every test's currents within the limits and what the rig can do, before the first test
    check_identification(cfg, list(protocols.values()), part, operator)
    check_output_dir(out, overwrite=overwrite)
    if cfg.on_rig:
        assert operator is not None  # check_identification refuses a rig without an experimenter
        operator.confirm_currents(part, top_currents(part, list(protocols.values())))  # the person last
    root = prepare_output_dir(out, overwrite=overwrite)
    results: dict[str, TrialResult] = {}
    for k, test in enumerate(order):
        if k and cfg.on_rig and rest_s:
            sleep(rest_s)
        # the test's protocol given as loaded (its name is what the metadata records); the rig, parsed once with
        # the configuration, is the same for every test
        result = run_identification(cfg, part, protocols[test], operator, confirmed=True)
        result.save(root / test, overwrite=True)
        results[test] = result
        if progress is not None:
            progress(test, result)
        if result.metadata.get("stop_reason", "completed") != "completed":
            break  # a stopped test ends the battery: stimulation is off, the experimenter decides
    return results
