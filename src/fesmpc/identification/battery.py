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
from dataclasses import replace
from pathlib import Path

from ..errors import InputError
from ..experiments.idprotocols import TESTS, IdentificationProtocol
from ..experiments.idrun import Operator, check_rig, run_identification
from ..experiments.protocols import load_protocol
from ..experiments.run import RunConfig
from ..model import load_participant
from ..results import TrialResult, prepare_output_dir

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
    operator : callable, optional
        Asked before each phase on a rig (see :func:`~fesmpc.experiments.idrun.run_identification`).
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
    part = load_participant(cfg.participant)
    order = [t for t in TESTS if t in tests]
    protocols = {t: _test_protocol(t) for t in order}
    for proto in protocols.values():
        proto.check_for(part)  # every test's currents within the limit before anything is stimulated
    check_rig(cfg, list(protocols.values()), part)  # and what the rig can do, before the first test
    if cfg.rig is not None and operator is None:
        raise InputError(
            "the battery on a rig needs the experimenter: give an operator (the command line asks before each phase)"
        )
    root = prepare_output_dir(out, overwrite=overwrite)
    results: dict[str, TrialResult] = {}
    for k, test in enumerate(order):
        if k and cfg.rig is not None and rest_s:
            sleep(rest_s)
        result = run_identification(replace(cfg, protocol=BATTERY[test]), part, protocols[test], operator)
        result.save(root / test, overwrite=True)
        results[test] = result
        if progress is not None:
            progress(test, result)
        if result.metadata.get("stop_reason", "completed") != "completed":
            break  # a stopped test ends the battery: stimulation is off, the experimenter decides
    return results
