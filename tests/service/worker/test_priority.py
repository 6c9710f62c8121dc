"""service.worker.priority: a worker lowers the niceness and scheduling class of every one of its threads,
in a scheduling group of its own, retrying the kernel's rate-limited autogroup write; read back from
/proc (proc(5)), not from what the code meant to set."""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from slam_service.service.store import StoreError
from slam_service.service.worker import (
    AUTOGROUP_ATTEMPTS,
    AUTOGROUP_RETRY_S,
    LocalProcessEngine,
    set_autogroup_niceness,
)

if TYPE_CHECKING:  # the fixtures' types
    from conftest import Setting


def _autogroup(pid: int) -> tuple[str, int] | None:
    """``/proc/PID/autogroup``: (group name, its niceness), None without autogroup scheduling."""
    try:
        fields = Path(f"/proc/{pid}/autogroup").read_text().split()
    except OSError:
        return None
    if len(fields) != 3:  # an empty file: autogroup scheduling is off (CI's sandbox reads it so)
        return None
    name, _, nice = fields
    return name, int(nice)


class _RateLimitedAutogroup:
    """An autogroup file that answers EAGAIN ``refusals`` times (the kernel's 100 ms rate limit), then takes
    the write; or refuses every write with ``error``."""

    def __init__(self, refusals: int, error: int = errno.EAGAIN) -> None:
        self.refusals, self.error, self.written, self.tries = refusals, error, "", 0

    def is_file(self) -> bool:
        return True

    def write_text(self, text: str) -> int:
        self.tries += 1
        if self.tries <= self.refusals:
            raise OSError(self.error, os.strerror(self.error))
        self.written = text
        return len(text)


def test_the_autogroup_niceness_is_retried_past_the_kernels_rate_limit(tmp_path: Path) -> None:
    slept: list[float] = []
    f = _RateLimitedAutogroup(refusals=3)
    assert set_autogroup_niceness(f, 17, sleep=slept.append)  # type: ignore[arg-type]
    assert f.written == "17" and f.tries == 4 and slept == [AUTOGROUP_RETRY_S] * 3
    assert AUTOGROUP_RETRY_S > 0.1  # the kernel's window: HZ / 10 jiffies
    slept.clear()
    never = _RateLimitedAutogroup(refusals=10**6)
    assert not set_autogroup_niceness(never, 17, sleep=slept.append)  # type: ignore[arg-type]
    assert never.tries == AUTOGROUP_ATTEMPTS and len(slept) == AUTOGROUP_ATTEMPTS - 1
    denied = _RateLimitedAutogroup(refusals=10**6, error=errno.EACCES)  # not the rate limit: no retry
    assert not set_autogroup_niceness(denied, 17, sleep=slept.append)  # type: ignore[arg-type]
    assert denied.tries == 1
    assert not set_autogroup_niceness(tmp_path / "absent", 17)  # autogroup scheduling compiled out


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
@pytest.mark.parametrize("background", [True, False])
def test_a_worker_and_all_its_threads_run_at_the_configured_priority(
    setting: Setting, background: bool, thread_stat: Callable[[int, int], dict[int, int]]
) -> None:
    own = os.nice(0)
    engine = LocalProcessEngine(setting.root, nice=7, background=background)
    try:
        engine.open("w1", setting.setup, None)
        for seq in range(3):  # the pipeline's own threads (OpenCV, the look-ahead observer) start now
            engine.ingest(seq)
        engine.wait_processed(2, timeout=120)
        pid = engine.pid
        assert pid is not None
        nice = thread_stat(pid, 19)
        assert len(nice) >= 3  # the pipe thread, the processing thread and the observer at least
        assert set(nice.values()) == {min(own + 7, 19)}, nice  # tid -> niceness
        policy = thread_stat(pid, 41)  # 0 SCHED_OTHER, 5 SCHED_IDLE
        assert set(policy.values()) == {os.SCHED_IDLE if background else os.SCHED_OTHER}, policy
        session = thread_stat(pid, 6)[pid]
        group, mine = _autogroup(pid), _autogroup(os.getpid())
        if background:  # a session, hence a scheduling group, of its own, as nice as the worker
            assert session == pid
            assert group is None or (group[0] != (mine or ("", 0))[0] and group[1] == min(own + 7, 19))
        else:
            assert session == os.getsid(0) and group == mine
        me = threading.get_native_id()
        assert thread_stat(os.getpid(), 19)[me] == own  # the caller is untouched
        assert thread_stat(os.getpid(), 41)[me] == os.SCHED_OTHER
    finally:
        engine.close()
    for bad in (-1, 20):
        with pytest.raises(StoreError, match="niceness"):
            LocalProcessEngine(setting.root, nice=bad)


_LOWER_IN_A_CHILD = """
import json, threading
from pathlib import Path
from slam_service.service.worker.priority import lower_priority
def stat(field):
    return {int(t.name): int((t / "stat").read_text().rsplit(")", 1)[1].split()[field - 3])
            for t in Path("/proc/self/task").iterdir()}
started, done = threading.Event(), threading.Event()
def wait():
    started.set()
    done.wait()
before = threading.Thread(target=wait, daemon=True)
before.start()
started.wait()
new = lower_priority(INCREMENT)
after = threading.Thread(target=done.wait, daemon=True)
after.start()
print(json.dumps({"returned": new, "nice": stat(19), "policy": stat(41), "after": after.native_id}))
done.set()
"""


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
@pytest.mark.parametrize("increment", [0, 4, 30])
def test_lower_priority_sets_the_threads_that_exist_and_those_started_later(increment: int) -> None:
    """In a child process (a niceness cannot be raised back): a thread started before the call and one
    started after it both end at the new niceness, capped at 19; without ``background`` the class stays
    SCHED_OTHER. An increment outside 0..19 is refused."""
    code = _LOWER_IN_A_CHILD.replace("INCREMENT", str(increment))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    if increment > 19:
        assert out.returncode != 0 and "niceness increment must be an integer in [0, 19]" in out.stderr
        return
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    want = min(os.nice(0) + increment, 19)
    assert got["returned"] == want
    assert len(got["nice"]) >= 3 and set(got["nice"].values()) == {want}, got  # main, before, after, ...
    assert str(got["after"]) in got["nice"]
    assert set(got["policy"].values()) == {os.SCHED_OTHER}
