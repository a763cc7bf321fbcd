"""A first run on an empty numba cache: compilation happens before the loop, never inside a control step."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

DATA = Path(__file__).parent / "data"

SCRIPT = """
import contextlib, json, time
import fesmpc
import fesmpc.experiments.run as trial
from numba.core import event
from fesmpc.kernel_cache import compiled_this_run

compiled, opened = [], []  # (time, kernel) of every compilation; when the rig was opened
class Compilations(event.Listener):
    def on_start(self, ev): ...
    def on_end(self, ev):
        f = ev.data["dispatcher"].py_func
        compiled.append((time.monotonic(), f.__module__ + "." + f.__qualname__))
event.register("numba:compile", Compilations())
open_rig = trial.open_rig
@contextlib.contextmanager
def watched(*args, **kw):  # the same rig, the time noted when a network rig would start to stream
    with open_rig(*args, **kw) as rig:
        rig.rig.warmup()  # the simulated leg's own kernels (a network rig has none here; the loop calls it again)
        opened.append(time.monotonic())
        yield rig
trial.open_rig = watched
res = fesmpc.run_protocol({protocol!r}, "P1", plant="exact", controller="nmpc", iterations=5, observer="offset")
after = [name for t, name in compiled if t >= opened[0]]
print(json.dumps({{"max_us": res.metrics.step_time_us["max"], "compiled": compiled_this_run(), "after_open": after}}))
"""


def test_first_run_on_an_empty_cache_times_no_compilation(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"), FESMPC_CACHE_DIR=str(tmp_path / "fesmpc"))
    code = SCRIPT.format(protocol=str(DATA / "short.toml"))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    # the run really compiled (the cache was empty): the NMPC's and the leg's kernels among them
    assert any("_gpm_kernels" in n for n in res["compiled"]) and any("plant" in n for n in res["compiled"])
    assert any("_ekf_kernels" in n for n in res["compiled"]), res["compiled"]  # the observer's too
    # nothing compiled once the rig was open (the simulated leg's own kernels aside, which a network rig does
    # not have): a network rig streams and watches from its connection on, and a compilation then costs
    # samples, as the offset-free NMPC's check of its reference once did
    assert res["after_open"] == [], res["after_open"]
    # compiling the NMPC's kernels takes seconds (this whole first run's compilation about 20 s on 2 cores);
    # a control step takes about 0.1 ms. 250 ms leaves room for a stall of a shared machine whose other core
    # runs the rest of the suite, and still fails by an order of magnitude if a step pays for a compilation.
    assert res["max_us"] < 250_000, res
