"""Process priority of a worker: SLAM is throughput work, the API's acknowledgements are latency work that
must not queue behind it for a CPU (DESIGN.md, "Process model").

By default (``background=True``) a worker (1) starts a session of its own, which on Linux with autogroup
scheduling is a CPU scheduling group of its own, given the worker's niceness: the kernel shares the CPUs
fairly between groups first, so a worker left in the API's group would spend the API's share and the
API's threads would wait behind the other groups of the machine even with the worker niced; (2) adds
``nice`` to its niceness; (3) puts every thread in ``SCHED_IDLE``, so within a group a waking API thread
always takes the CPU first. None of this needs a privilege; on an idle machine a worker runs as fast as
any. A worker in its own session does not get the terminal's SIGINT: it exits when its parent's pipe
closes.
"""

from __future__ import annotations

import errno
import logging
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Final

from slam_service.service.store import check_int

MAX_NICE: Final = 19
# Workers run this much nicer than the API process (module docstring).
DEFAULT_WORKER_NICE: Final = 10
# ... in a scheduling group of their own and the SCHED_IDLE class (module docstring).
DEFAULT_WORKER_BACKGROUND: Final = True
# the kernel's rate limit on autogroup niceness changes is 100 ms: 10 attempts span a second
AUTOGROUP_ATTEMPTS: Final = 10
AUTOGROUP_RETRY_S: Final = 0.11

log = logging.getLogger(__name__)


def lower_priority(increment: int, *, background: bool = False) -> int:
    """Add ``increment`` (0..19) to this process's niceness (at most 19); returns the new niceness. With
    ``background`` (Linux) the process also leaves the API's scheduling group and class (module
    docstring): a new session (``setsid``) is a new autogroup, given the same niceness, and every thread
    goes to ``SCHED_IDLE``.

    On Linux a niceness and a scheduling class belong to a thread and a new thread inherits its creator's:
    the threads that exist already (numpy's OpenBLAS pool starts when numpy is imported, before
    ``worker_main`` runs) are set one by one from ``/proc/self/task``, and every thread started later (the
    pipeline's, OpenCV's and gtsam's pools) inherits the main thread's. None of this needs a privilege
    (raising a niceness, entering ``SCHED_IDLE``, a new session); what the system lacks is skipped."""
    increment = check_int(increment, "worker niceness increment", 0, MAX_NICE)
    target = min(os.getpriority(os.PRIO_PROCESS, 0) + increment, MAX_NICE)
    tasks = Path("/proc/self/task")
    if not tasks.is_dir():  # not Linux: the niceness is the process's
        return os.nice(target - os.getpriority(os.PRIO_PROCESS, 0))
    policy = getattr(os, "SCHED_IDLE", None) if background else None
    if background:
        _own_autogroup(target)
    for task in tasks.iterdir():
        try:
            os.setpriority(os.PRIO_PROCESS, int(task.name), target)
            if policy is not None:
                os.sched_setscheduler(int(task.name), policy, os.sched_param(0))
        except ProcessLookupError:  # a thread that ended meanwhile
            continue
    return os.getpriority(os.PRIO_PROCESS, 0)


def own_session() -> None:
    """Become the leader of a new session (its own autogroup), unless it is one already."""
    if os.getsid(0) != os.getpid():
        os.setsid()


def _own_autogroup(niceness: int) -> None:
    """Start a new session, hence (with ``CONFIG_SCHED_AUTOGROUP``) a new CPU scheduling group, and set that
    group's niceness: the kernel shares the CPUs fairly between groups first, so a worker in the API's group
    would spend the API's share (module docstring). In a session of its own already (a warm
    spare starts one before it knows its priority) only the niceness is set."""
    own_session()
    set_autogroup_niceness(Path("/proc/self/autogroup"), niceness)


def set_autogroup_niceness(
    autogroup: Path, niceness: int, *, sleep: Callable[[float], object] = time.sleep
) -> bool:
    """Write ``niceness`` to the ``/proc/PID/autogroup`` file; False (logged) when the kernel refuses.

    Without CAP_SYS_ADMIN the kernel takes one autogroup niceness change per 100 ms, system-wide, and
    answers EAGAIN to the others (kernel/sched/autogroup.c): workers started together retry past it."""
    if not autogroup.is_file():
        return False
    for attempt in range(AUTOGROUP_ATTEMPTS):
        try:
            autogroup.write_text(str(niceness))
            return True
        except OSError as e:
            if e.errno != errno.EAGAIN or attempt == AUTOGROUP_ATTEMPTS - 1:
                log.info("cannot set the autogroup's niceness (%s)", e)  # disabled, or a kernel that refuses
                return False
            sleep(AUTOGROUP_RETRY_S)
    return False
