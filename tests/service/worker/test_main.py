"""service.worker.main: the worker process's entry point answers its first request, an open, with the
session or with the reason it cannot open one; the errors come back through the pipe, the process ends."""

from __future__ import annotations

import multiprocessing
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from slam_service.service.engine import EngineError, Estimate, QueryRequest, ReplaySnapshot, Reply
from slam_service.service.worker import LocalProcessEngine, worker_main

if TYPE_CHECKING:  # the fixtures' types
    from conftest import Setting


def _snapshot_of(session_id: str) -> bytes:
    return ReplaySnapshot(session_id, 2, 3, "0" * 64, 3, Estimate(session_id, "ok", "")).encode()


@pytest.mark.parametrize(
    ("config", "snapshot", "message"),
    [
        ({"tracking": {"ratio": 5.0}}, None, "session 'w2': config.tracking.ratio"),
        (None, _snapshot_of("w1"), "snapshot is of session 'w1', not 'w2'"),
        (None, b"{not json", "snapshot is not JSON"),
    ],
)
def test_open_errors_come_back_from_the_worker(
    setting: Setting, config: dict | None, snapshot: bytes | None, message: str
) -> None:
    engine = LocalProcessEngine(setting.root)
    with pytest.raises(EngineError) as e:
        engine.open("w2", setting.setup, config, snapshot=snapshot)
    assert message in str(e.value)
    assert not engine.alive
    engine.close()
    log = (setting.root / "sessions" / "w2" / "logs" / "worker.log").read_text()
    assert "open failed: " in log and message in log


def test_a_first_request_other_than_open_is_refused_and_the_worker_exits(tmp_path: Path) -> None:
    ctx = multiprocessing.get_context("spawn")
    parent, child = ctx.Pipe(duplex=True)
    proc = ctx.Process(target=worker_main, args=(child, str(tmp_path / "worker.log"), None), daemon=True)
    proc.start()
    child.close()
    try:
        parent.send(QueryRequest(7, "status"))
        assert parent.poll(120), "no reply from the worker"
        reply = parent.recv()
        assert isinstance(reply, Reply) and reply.rid == 7 and reply.value is None
        assert reply.error is not None and reply.error.startswith("the first request must be open")
        proc.join(timeout=60)
        assert proc.exitcode == 0
    finally:
        parent.close()
        if proc.is_alive():
            proc.kill()
            proc.join()
