"""Real-time priority for the control loop and the device I/O thread (Linux).

On a lab laptop the loop shares the processor with everything else. :func:`request_realtime` asks the
operating system, for the calling thread, for

* the ``SCHED_FIFO`` scheduling policy at a fixed priority (``os.sched_setscheduler``): the thread runs as
  soon as it is ready, before every normal process;
* a core of its own (``os.sched_setaffinity``), so it is not migrated;
* locked memory (``mlockall(MCL_CURRENT | MCL_FUTURE)`` through ``ctypes``): no page of the process is swapped
  out or faulted in mid-session.

Whatever it cannot get it says, with how to allow it (``ulimit -r`` / ``rtprio`` in
``/etc/security/limits.conf``, the ``CAP_SYS_NICE`` capability; ``ulimit -l`` / ``CAP_IPC_LOCK``), and never
fails the session for it: a session without real-time priority is still safe (its deadlines are checked).
What was in force goes into the session log's metadata. :meth:`RealtimeGrant.release` gives it back.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import threading
from dataclasses import dataclass, field
from typing import Any

from .errors import InputError

__all__ = ["RealtimeGrant", "request_realtime"]

_MCL_CURRENT, _MCL_FUTURE = 1, 2


@dataclass
class RealtimeGrant:
    """What :func:`request_realtime` obtained for one thread.

    Attributes
    ----------
    thread : str
        Name of the thread it applies to.
    fifo_priority : int or None
        The ``SCHED_FIFO`` priority in force (None: not granted).
    cpu : int or None
        The core the thread is pinned to (None: not pinned).
    memory_locked : bool
        Whether the process's memory is locked.
    problems : list of str
        What could not be had, and how to allow it.
    """

    thread: str
    fifo_priority: int | None = None
    cpu: int | None = None
    memory_locked: bool = False
    problems: list[str] = field(default_factory=list)
    _previous: tuple[int, int, set[int] | None] | None = field(default=None, repr=False, init=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (for the log's metadata)."""
        return {
            "thread": self.thread,
            "sched_fifo_priority": self.fifo_priority,
            "cpu": self.cpu,
            "memory_locked": self.memory_locked,
            "problems": list(self.problems),
        }

    def release(self) -> None:
        """Return the calling thread to the policy, priority and cores it had (memory stays locked for the
        process: other threads may still need it)."""
        if self._previous is None:
            return
        policy, prio, cpus = self._previous
        try:
            os.sched_setscheduler(0, policy, os.sched_param(prio))
        except OSError:
            pass
        if cpus is not None:
            try:
                os.sched_setaffinity(0, cpus)
            except OSError:
                pass
        self._previous = None


def _mlockall() -> str | None:
    libc_name = ctypes.util.find_library("c")
    if libc_name is None:
        return "memory not locked: the C library was not found"
    libc = ctypes.CDLL(libc_name, use_errno=True)
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        return (
            f"memory not locked ({os.strerror(err)}): allow it with `ulimit -l unlimited` (memlock in "
            "/etc/security/limits.conf) or the CAP_IPC_LOCK capability"
        )
    return None


def request_realtime(*, fifo_priority: int = 50, cpu: int | None = None, lock_memory: bool = True) -> RealtimeGrant:
    """Ask for real-time scheduling of the calling thread; report what was granted and what was not.

    Parameters
    ----------
    fifo_priority : int
        ``SCHED_FIFO`` priority, 1 (lowest) to 99 [-]. The device I/O thread should get one more than the loop
        (it must never wait behind it); both stay below the kernel's own threads at 99.
    cpu : int, optional
        Pin the thread to this core (None: leave the affinity as it is).
    lock_memory : bool
        Lock the process's memory (``mlockall``).

    Returns
    -------
    RealtimeGrant
        What is in force, and a ``problems`` entry for everything that is not.
    """
    if not 1 <= int(fifo_priority) <= 99:
        raise InputError(f"`fifo_priority` must be in [1, 99], got {fifo_priority!r}")
    grant = RealtimeGrant(threading.current_thread().name)
    if not hasattr(os, "sched_setscheduler"):
        grant.problems.append("real-time scheduling is not available on this operating system (Linux only)")
        return grant
    previous_policy = os.sched_getscheduler(0)
    previous_prio = os.sched_getparam(0).sched_priority
    previous_cpus = os.sched_getaffinity(0) if cpu is not None else None
    grant._previous = (previous_policy, previous_prio, previous_cpus)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(fifo_priority)))
        grant.fifo_priority = int(fifo_priority)
    except PermissionError:
        grant.problems.append(
            f"SCHED_FIFO priority {fifo_priority} not allowed: raise the limit with `ulimit -r {fifo_priority}` "
            "(rtprio in /etc/security/limits.conf) or grant the CAP_SYS_NICE capability "
            "(e.g. `sudo setcap cap_sys_nice+ep $(readlink -f $(which python3))`)"
        )
    except OSError as err:
        grant.problems.append(f"SCHED_FIFO not set: {err}")
    if cpu is not None:
        available = os.sched_getaffinity(0)
        if cpu not in available:
            grant.problems.append(f"cannot pin to core {cpu}: this process may run on cores {sorted(available)}")
        else:
            try:
                os.sched_setaffinity(0, {cpu})
                grant.cpu = cpu
            except OSError as err:
                grant.problems.append(f"cannot pin to core {cpu}: {err}")
    if lock_memory:
        problem = _mlockall()
        if problem is None:
            grant.memory_locked = True
        else:
            grant.problems.append(problem)
    return grant
