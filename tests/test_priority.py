"""Real-time priority: granted where allowed (this test runs as root in CI), refused with instructions where
not (a child process that dropped to an unprivileged user), and given back afterwards."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from fesmpc.priority import request_realtime

CHILD = """
import ctypes.util, json, os, resource, sys
from fesmpc.priority import request_realtime  # imported first: nobody cannot read root's files
ctypes.util.find_library("c")
resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
resource.setrlimit(resource.RLIMIT_MEMLOCK, (0, 0))
os.setgid(65534); os.setuid(65534)  # nobody: no CAP_SYS_NICE, no CAP_IPC_LOCK
g = request_realtime(fifo_priority=40, cpu=0)
print(json.dumps(g.to_dict() | {"policy": os.sched_getscheduler(0)}))
"""


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to test both the granted and the refused path")
def test_granted_to_root_and_given_back():
    before = (os.sched_getscheduler(0), os.sched_getaffinity(0))
    g = request_realtime(fifo_priority=10, cpu=sorted(os.sched_getaffinity(0))[0], lock_memory=False)
    try:
        assert g.fifo_priority == 10 and os.sched_getscheduler(0) == os.SCHED_FIFO
        assert os.sched_getparam(0).sched_priority == 10 and len(os.sched_getaffinity(0)) == 1
        assert g.problems == [] and g.to_dict()["sched_fifo_priority"] == 10
    finally:
        g.release()
    assert (os.sched_getscheduler(0), os.sched_getaffinity(0)) == before


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to drop to an unprivileged user")
def test_refused_without_privilege_says_how_to_allow_it():
    out = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, check=True)
    d = json.loads(out.stdout)
    assert d["sched_fifo_priority"] is None and d["policy"] == os.SCHED_OTHER and d["memory_locked"] is False
    text = " ".join(d["problems"])
    assert "ulimit -r 40" in text and "CAP_SYS_NICE" in text
    assert "ulimit -l" in text and "CAP_IPC_LOCK" in text
    assert d["cpu"] == 0  # pinning needs no privilege


def test_priority_out_of_range_is_refused():
    from fesmpc.errors import InputError

    with pytest.raises(InputError, match=r"`fifo_priority` must be in \[1, 99\], got 0"):
        request_realtime(fifo_priority=0)
