"""Processes of a running service read from /proc: memory, CPU time, scheduler delay, children and the
session a worker serves (psutil is not installed)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from benchmarks.service.common import WORKER_LOG


@dataclass(frozen=True)
class ProcMem:
    """Memory of one process [MB] from ``/proc/PID/status``: resident, resident anonymous, peak resident."""

    pid: int
    rss_mb: float
    anon_mb: float
    hwm_mb: float


def read_mem(pid: int) -> ProcMem | None:
    """VmRSS / RssAnon / VmHWM of ``pid``, None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    want = ("VmRSS", "RssAnon", "VmHWM")
    kb = {k: float(v.split()[0]) for k, _, v in (ln.partition(":") for ln in text.splitlines()) if k in want}
    try:
        return ProcMem(pid, kb["VmRSS"] / 1024, kb["RssAnon"] / 1024, kb["VmHWM"] / 1024)
    except KeyError:  # a zombie has no memory lines
        return None


def children(pid: int) -> list[int]:
    """Direct child processes of ``pid`` (field 4 of ``/proc/*/stat``)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            out.append(int(d.name))
    return out


def worker_session(pid: int) -> str | None:
    """The session of a worker process: its stdout is ``sessions/<id>/logs/worker.log`` (worker.py)
    after it started; None for another process (multiprocessing's resource tracker) or a worker still
    starting."""
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
        if b"spawn_main" not in cmd:
            return None
        m = WORKER_LOG.search(os.readlink(f"/proc/{pid}/fd/1"))
    except OSError:
        return None
    return m.group(1) if m else None


def cpu_s(pid: int) -> float | None:
    """User + system CPU time of ``pid`` [s] (fields 14 and 15 of ``/proc/PID/stat``), None when gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_delay_s(pid: int) -> float | None:
    """Time the threads of ``pid`` spent runnable but waiting for a CPU [s]: the sum over its live threads
    of field 2 of ``/proc/PID/task/TID/schedstat`` (the kernel's run-queue delay), None when gone."""
    total = 0
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return None
    for t in tasks:
        try:
            total += int((t / "schedstat").read_text().split()[1])
        except (OSError, IndexError, ValueError):
            continue  # a thread that ended meanwhile
    return total / 1e9


def load1() -> float:
    return os.getloadavg()[0]
