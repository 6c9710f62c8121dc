"""service.worker.process_engine: the API side of a worker process (its death detected and reported with
the worker's log) and the pool of warm spares (a session opened in one gives the same results)."""

from __future__ import annotations

import os
import signal
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
import pytest

from slam_service.service.engine import SessionEngine, WorkerDied
from slam_service.service.worker import LOG_NAME, LocalProcessEngine, SparePool

if TYPE_CHECKING:  # the fixtures' types
    from conftest import Setting


def test_local_engine_implements_the_protocol() -> None:
    engine = LocalProcessEngine("/nonexistent-data-dir")
    assert isinstance(engine, SessionEngine)
    assert not engine.alive and engine.pid is None


def test_a_killed_worker_is_detected_and_every_call_says_so(setting: Setting) -> None:
    engine = LocalProcessEngine(setting.root)
    try:
        engine.open("w1", setting.setup, None)
        engine.ingest(0)
        engine.wait_processed(0, timeout=120)
        pid = engine.pid
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        # the reader thread ends once it has recorded why the worker is gone
        assert engine._reader is not None
        engine._reader.join(timeout=60)
        assert not engine._reader.is_alive()
        assert not engine.alive and engine.exitcode == -signal.SIGKILL
        with pytest.raises(WorkerDied, match="died \\(exit code -9\\)"):
            engine.estimate()
        with pytest.raises(WorkerDied):
            engine.ingest(1)
    finally:
        engine.close()


def test_a_warm_spare_opens_the_session_and_reproduces_the_pipeline(
    setting: Setting, wait_for: Callable[..., bool], thread_stat: Callable[[int, int], dict[int, int]]
) -> None:
    pool = SparePool(setting.root, size=1)
    pool.start()
    try:
        assert wait_for(lambda: pool.spawned == 1 and len(pool._ready) == 1)
        spare_pid = pool._ready[0].proc.pid
        engine = LocalProcessEngine(setting.root, spares=pool)
        try:
            info = engine.open("w1", setting.setup, None)
            assert engine.warm is True and info.pid == spare_pid == engine.pid
            assert wait_for(lambda: pool.spawned == 2)  # taken: a replacement is on its way
            for seq in range(setting.n):
                engine.ingest(seq)
            engine.wait_processed(setting.n - 1, timeout=120)
            trajectory = engine.trajectory()
        finally:
            engine.close()
        np.testing.assert_array_equal(trajectory.poses, setting.ref.trajectory.poses)
        # from the open on, the spare's output is the session's log, not the spares' log
        session_log = (setting.root / "sessions" / "w1" / "logs" / LOG_NAME).read_text()
        assert f"worker[{spare_pid}]" in session_log and "session w1 open" in session_log
        assert "session w1 open" not in (setting.root / "logs" / "spare-worker.log").read_text()
        # the replacement waits at the caller's priority, in its own session, and takes the engine's at open
        assert wait_for(lambda: len(pool._ready) == 1)
        spare = pool._ready[0].proc.pid
        assert spare is not None and thread_stat(spare, 19)[spare] == os.nice(0)
        other = LocalProcessEngine(setting.root, nice=3, background=True, spares=pool)
        try:
            other.open("w2", setting.setup, None)
            assert other.warm is True and other.pid == spare
            assert set(thread_stat(spare, 19).values()) == {min(os.nice(0) + 3, 19)}
            assert set(thread_stat(spare, 41).values()) == {os.SCHED_IDLE}
            assert thread_stat(spare, 6)[spare] == spare  # its own session
        finally:
            other.close()
    finally:
        pool.close()
    assert pool.take() is None  # closed: nothing is handed out any more
