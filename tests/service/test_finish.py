"""service.finish through the operation runner: the request closes the session and makes one operation
(idempotent; a new one after a failure), refuses failed sessions and sessions an upload fills, the job
stores both stages, appends a ``finished`` event and evicts the worker; an unfinished operation resumes at
start-up; a session deleted before its finish ran cancels it.

The runner drives a real ``SessionManager`` and ``FrameStore`` over the in-process fake engine (no
pipeline: no keyframes, so no adjustment runs). The real pipeline, the byte-for-byte comparison with
``slam-service run --final-ba`` and a kill -9 during the adjustment are in tests/api/test_routes_finish.py.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from slam_service.geometry.camera import CameraModel
from slam_service.service.engine import FinishedEvent, SessionSetup
from slam_service.service.files import FrameStore
from slam_service.service.finish import FINISH_KIND, request_finish
from slam_service.service.operations import OperationRunner
from slam_service.service.sessions import SessionManager
from slam_service.service.stage_files import is_finished, read_stage
from slam_service.service.store import ANY_OWNER, ConflictError, NotFoundError, OperationRecord
from slam_service.service.upload_errors import CANCELLED, INTERNAL
from slam_service.service.upload_staging import KIND as UPLOAD_KIND
from tests.support.fake_engine import FakeEngine

SETUP = SessionSetup("rgbd", (CameraModel(64, 48, 50.0, 50.0, 31.5, 23.5),), (np.eye(4),), 1000.0)


class Service:
    def __init__(self, root: Path) -> None:
        self.frames = FrameStore.open(root)
        self.made: list[FakeEngine] = []
        self.manager = SessionManager(
            self.frames, engine_factory=lambda: FakeEngine(self.frames, made=self.made), max_live=2
        )
        self.runner = OperationRunner(self.frames, self.manager, poll_s=0.02)
        self.store = self.frames.store

    def session(self, sid: str, frames: int, owner: str | None = None) -> None:
        self.store.create_session("rgbd", SETUP.to_document(), owner_key_id=owner, session_id=sid)
        for s in range(frames):
            parts = {"image": f"image {s}".encode(), "depth": f"depth {s}".encode()}
            self.manager.put_frame(sid, s, 1_000_000 * (s + 1), parts)

    def wait(self, op_id: str, timeout_s: float = 30.0) -> OperationRecord:
        deadline = time.monotonic() + timeout_s
        while True:
            op = self.store.get_operation(op_id, owner=ANY_OWNER)
            if op.done:
                return op
            assert time.monotonic() < deadline, f"operation {op_id} not done: {op}"
            time.sleep(0.01)

    def close(self) -> None:
        self.runner.shutdown()
        self.manager.shutdown()
        self.frames.close()


@pytest.fixture
def svc(tmp_path: Path) -> Iterator[Service]:
    s = Service(tmp_path / "data")
    yield s
    s.close()


def test_a_finish_closes_the_session_stores_both_stages_and_reports(svc: Service) -> None:
    svc.session("a", 3)
    svc.runner.start()
    op, created = svc.runner.finish("a", owner=None)
    assert created and op.kind == FINISH_KIND and op.session_id == "a"
    assert svc.store.get_session("a", owner=None).state == "closed"  # at once, before the job ran
    with pytest.raises(ConflictError, match="session 'a' is closed"):
        svc.frames.put_frame("a", 3, 4_000_000, {"image": b"late", "depth": b"late"})
    done = svc.wait(op.id)
    assert done.state == "succeeded" and done.metadata["stage"] == "finished"
    assert done.metadata["frames_total"] == done.metadata["frames_done"] == 3
    assert done.response == {
        "session_id": "a",
        "frames": 3,
        "keyframes": 0,
        "final_ba": None,
        "note": "no final bundle adjustment: the session has 0 keyframes, and it needs at least 2",
    }
    exports = svc.frames.data_dir.exports_dir("a")
    assert is_finished(exports)
    for stage in ("online", "final"):
        got = read_stage(exports, stage)
        assert got is not None and len(got.trajectory) == 0 and got.points.p_w.shape == (0, 3)
    finished = [e for e in svc.manager.events("a").after(0) if isinstance(e, FinishedEvent)]
    assert len(finished) == 1 and finished[0].operation_id == op.id
    assert finished[0].bundle_adjustment is False and finished[0].frames_processed == 3
    assert svc.manager.live_sessions() == []  # the worker, whose map the adjustment moved, is evicted


def test_finishing_again_answers_the_same_operation_and_after_a_failure_a_new_one(svc: Service) -> None:
    svc.session("a", 1)
    first, created = request_finish(svc.store, "a", owner=None)
    again, created_again = request_finish(svc.store, "a", owner=None)
    assert created and not created_again and again.id == first.id
    svc.runner.start()
    svc.runner.finish("a", owner=None)  # queues the pending one
    assert svc.wait(first.id).state == "succeeded"
    op, created = svc.runner.finish("a", owner=None)
    assert not created and op.id == first.id and op.done
    # a failed finish (e.g. the adjustment raised) is started again by the next request
    svc.session("b", 1)
    failed, _ = request_finish(svc.store, "b", owner=None)
    svc.store.finish_operation(failed.id, "failed", error={"code": 13, "message": "boom"})
    retry, created = svc.runner.finish("b", owner=None)
    assert created and retry.id != failed.id
    assert svc.wait(retry.id).state == "succeeded"


def test_what_cannot_be_finished(svc: Service) -> None:
    svc.session("a", 1, owner="key1")
    with pytest.raises(NotFoundError, match="session 'a' not found"):
        request_finish(svc.store, "a", owner="key2")  # another key's session: as if it did not exist
    with pytest.raises(NotFoundError):
        request_finish(svc.store, "zz", owner=None)
    svc.store.set_session_state("a", "failed", owner=ANY_OWNER)
    with pytest.raises(ConflictError, match="session 'a' failed"):
        request_finish(svc.store, "a", owner="key1")
    svc.session("b", 0)
    upload, _ = svc.store.create_operation(
        UPLOAD_KIND, {"stage": "queued"}, owner_key_id=None, session_id="b"
    )
    with pytest.raises(ConflictError, match=f"being filled by upload operation '{upload.id}'"):
        request_finish(svc.store, "b", owner=None)
    assert svc.store.get_session("b", owner=None).state == "open"  # nothing changed
    assert svc.store.session_operation("b", FINISH_KIND) is None


def test_an_unfinished_finish_resumes_at_start_up(svc: Service) -> None:
    svc.session("a", 2)
    op, _ = request_finish(svc.store, "a", owner=None)  # the server stopped before its job ran
    assert svc.runner.start() == [op.id]
    assert svc.wait(op.id).state == "succeeded"
    assert is_finished(svc.frames.data_dir.exports_dir("a"))


def test_a_session_deleted_before_its_finish_ran_cancels_it(svc: Service) -> None:
    svc.session("a", 1)
    op, _ = request_finish(svc.store, "a", owner=None)
    svc.manager.session_deleted("a")
    svc.frames.delete_session("a", owner=None)
    svc.runner.start()
    done = svc.wait(op.id)
    assert done.state == "cancelled" and done.error is not None and done.error["code"] == CANCELLED
    assert "deleted" in done.error["message"]


def test_a_finish_that_cannot_store_its_results_fails_naming_why_and_can_be_asked_again(svc: Service) -> None:
    svc.session("a", 1)
    exports = svc.frames.data_dir.exports_dir("a")
    exports.parent.mkdir(parents=True, exist_ok=True)
    exports.write_bytes(b"not a directory")  # where the stages go
    svc.runner.start()
    op, _ = svc.runner.finish("a", owner=None)
    done = svc.wait(op.id)
    assert done.state == "failed" and done.error is not None and done.error["code"] == INTERNAL
    assert done.error["message"].startswith("FileExistsError") and str(exports) in done.error["message"]
    exports.unlink()
    retry, created = svc.runner.finish("a", owner=None)
    assert created and svc.wait(retry.id).state == "succeeded" and is_finished(exports)
