"""service.sessions: the cap, idle eviction, restarts and restores, frame order, the frame hand-over.

The policy tests run the manager over an in-process fake engine (a deterministic stand-in for the
SessionEngine protocol, so they need no worker); the crash test kills a real worker with SIGKILL and
compares the restored session's trajectory with the same pipeline run uninterrupted in this process."""

from __future__ import annotations

import json
import logging
import multiprocessing.connection
import os
import signal
import threading
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from slam_service.geometry.camera import CameraModel
from slam_service.io.sequence import open_sequence
from slam_service.messages import Trajectory
from slam_service.pipeline.run import sensor_setup
from slam_service.pipeline.slam import SlamPipeline
from slam_service.service.engine import (
    EngineError,
    EngineInfo,
    EngineStatus,
    Estimate,
    Event,
    EventSink,
    FinishResult,
    FrameErrorEvent,
    KeyframeMap,
    MapPoints,
    PoseCovariances,
    PoseEvent,
    SessionEngine,
    SessionSetup,
    Snapshot,
    StageResults,
    WorkerDied,
)
from slam_service.service.files import FrameStore
from slam_service.service.session_errors import (
    CapacityError,
    FrameOrderError,
    ServiceStoppingError,
    SessionDeletedError,
    SessionFailedError,
)
from slam_service.service.sessions import SessionManager
from slam_service.service.store import (
    ANY_OWNER,
    ConflictError,
    FrameOrderConflict,
    NotFoundError,
    RejectedFrame,
    StoreError,
)
from slam_service.service.worker import LocalProcessEngine
from slam_service.sim.sequence import SimulationConfig, simulate_sequence

SETUP = SessionSetup("rgbd", (CameraModel(64, 48, 50.0, 50.0, 31.5, 23.5),), (np.eye(4),), 1000.0)


class FakeEngine:
    """Processes a frame by reading its record from the store; a snapshot lists the seqs processed, and a
    restore re-processes them (as the replay snapshots do). ``hold`` keeps ingests pending."""

    def __init__(self, frames: FrameStore, made: list[FakeEngine]) -> None:
        self.frames = frames
        self.processed: list[int] = []
        self.queue: list[int] = []
        self.hold = False
        self.die_on_finish = False  # a kill -9 while the finish is asked: the call gets WorkerDied
        self.finishes = 0
        self.opened_with: bytes | None = None
        self.session_id = ""
        self._alive = False
        self._event_id = 0
        self._sink: EventSink | None = None
        made.append(self)

    def open(
        self,
        session_id: str,
        setup: SessionSetup,
        config: Mapping[str, Any] | None = None,
        *,
        snapshot: bytes | None = None,
        on_event: EventSink | None = None,
    ) -> EngineInfo:
        assert setup.cameras == SETUP.cameras
        self.session_id, self._sink, self.opened_with, self._alive = session_id, on_event, snapshot, True
        upto = None
        if snapshot is not None:
            doc = json.loads(snapshot)
            upto = doc["upto"]
            for seq in doc["seqs"]:
                self._process(seq)
        return EngineInfo(session_id, 1234, "rgbd", (), upto)

    def _process(self, seq: int) -> None:
        stored = self.frames.read_frame(self.session_id, seq)
        self.processed.append(seq)
        self._event_id += 1
        event: Event = PoseEvent(self._event_id, seq, stored.record.t_ns, "ok", "fake", None, 0)
        if stored.parts["image"].startswith(b"undecodable"):  # as the worker reports a frame it cannot decode
            event = FrameErrorEvent(self._event_id, seq, f"frame seq {seq}: fake: not a decodable image")
        if self._sink is not None:
            self._sink(event)

    def _check(self) -> None:
        if not self._alive:
            raise WorkerDied(f"fake engine of {self.session_id!r} is dead")

    def ingest(self, seq: int) -> None:
        self._check()
        self.queue.append(seq)
        if not self.hold:
            self.drain()

    def drain(self) -> None:
        while self.queue:
            self._process(self.queue.pop(0))

    def estimate(self) -> Estimate:
        self._check()
        return Estimate(self.session_id, "ok", None, self.processed[-1] if self.processed else None)

    def status(self) -> EngineStatus:
        self._check()
        last = self.processed[-1] if self.processed else None
        return EngineStatus(
            self.session_id, 1234, True, last, last, len(self.processed), 0, 0, len(self.queue),
            self._event_id, False, "none",
        )  # fmt: skip

    def wait_processed(self, seq: int, timeout: float) -> EngineStatus:
        self.drain()
        return self.status()

    def trajectory(self, *, keyframes: bool = False) -> Trajectory:
        self._check()
        t = [self.frames.store.get_frame(self.session_id, s).t_ns for s in self.processed]
        return Trajectory(np.array(t, np.int64), np.tile(np.eye(4), (len(t), 1, 1)))

    def landmarks(self) -> MapPoints:
        return MapPoints(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3), np.uint8))

    def keyframe_map(self) -> KeyframeMap:
        raise EngineError(
            "the fake engine keeps no keyframes (the real one: tests/service/worker/test_child_session.py)"
        )

    def keyframe_covariances(self) -> PoseCovariances:
        return PoseCovariances(np.zeros(0, np.int64), np.zeros((0, 6, 6)))

    def snapshot(self) -> Snapshot:
        self._check()
        upto = self.processed[-1] if self.processed else -1
        return Snapshot(upto, json.dumps({"upto": upto, "seqs": self.processed}).encode())

    def finish(self, timeout: float) -> FinishResult:
        """Every queued frame, then its results as both stages (it has no keyframes to adjust)."""
        self._check()
        self.finishes += 1
        if self.die_on_finish:
            self._alive = False
            raise WorkerDied(f"fake engine of {self.session_id!r} was killed during the finish")
        self.drain()
        kmap = KeyframeMap(
            SETUP.cameras[0],
            np.zeros(0, np.int64),
            np.zeros(0, np.int64),
            np.zeros((0, 4, 4)),
            self.landmarks(),
            np.zeros(0, np.int64),
            np.zeros(0, np.int64),
            np.zeros((0, 2)),
        )
        results = StageResults(self.trajectory(), self.trajectory(keyframes=True), kmap)
        return FinishResult(results, results, len(self.processed), 0, None, "fake: no keyframes")

    def close(self) -> None:
        self._alive = False

    def kill(self) -> None:
        self._alive = False

    @property
    def alive(self) -> bool:
        return self._alive


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def frames(tmp_path: Path) -> Iterator[FrameStore]:
    fs = FrameStore.open(tmp_path / "data")
    for sid in "abc":
        fs.store.create_session("rgbd", SETUP.to_document(), owner_key_id=None, session_id=sid)
    yield fs
    fs.close()


def _manager(frames: FrameStore, made: list[FakeEngine], **kw: Any) -> tuple[SessionManager, Clock]:
    clock = Clock()
    return SessionManager(frames, engine_factory=lambda: FakeEngine(frames, made), clock=clock, **kw), clock


def _parts(seq: int, tag: str = "") -> dict[str, bytes]:
    return {"image": f"image {seq}{tag}".encode(), "depth": f"depth {seq}".encode()}


def _put(m: SessionManager, sid: str, *seqs: int) -> None:
    for s in seqs:
        assert m.put_frame(sid, s, 1_000_000 * (s + 1), _parts(s)).status == "created"


def test_the_fake_is_a_session_engine(frames: FrameStore) -> None:
    assert isinstance(FakeEngine(frames, []), SessionEngine)


def test_finish_processes_every_frame_then_answers_and_survives_a_dying_worker(frames: FrameStore) -> None:
    made: list[FakeEngine] = []
    m, _ = _manager(frames, made)
    _put(m, "a", 0, 1, 2)
    made[0].hold = True
    _put(m, "a", 3)  # queued in the engine: the finish comes after it
    made[0].die_on_finish = True
    result = m.finish("a", timeout=10)
    # the first worker died while asked; its replacement restored the session and answered
    assert len(made) == 2 and not made[0].alive and made[1].alive and made[1].finishes == 1
    assert made[1].processed == [0, 1, 2, 3] and result.frames_processed == 4
    np.testing.assert_array_equal(result.final.trajectory.t_ns, [1_000_000, 2_000_000, 3_000_000, 4_000_000])


def test_finish_does_not_restart_a_worker_while_the_service_stops(frames: FrameStore) -> None:
    made: list[FakeEngine] = []
    m, _ = _manager(frames, made)
    _put(m, "a", 0)
    made[0].die_on_finish = True
    m._stop.set()  # what shutdown() sets first
    with pytest.raises(ServiceStoppingError, match="session 'a': the service is stopping"):
        m.finish("a", timeout=10)
    assert len(made) == 1


def test_finish_of_a_worker_that_keeps_dying_fails_the_session(frames: FrameStore) -> None:
    made: list[FakeEngine] = []
    m = SessionManager(frames, engine_factory=lambda: _dying(frames, made), max_restarts=2, clock=Clock())
    _put(m, "a", 0)
    with pytest.raises(SessionFailedError, match="died 3 times"):
        m.finish("a", timeout=10)
    assert frames.store.get_session("a", owner=None).state == "failed" and len(made) == 3


def _dying(frames: FrameStore, made: list[FakeEngine]) -> FakeEngine:
    engine = FakeEngine(frames, made)
    engine.die_on_finish = True
    return engine


def test_frames_are_stored_then_ingested_in_seq_order(frames: FrameStore) -> None:
    made: list[FakeEngine] = []
    m, _ = _manager(frames, made)
    _put(m, "a", 0, 1, 2, 5)
    assert made[0].processed == [0, 1, 2, 5]
    assert m.put_frame("a", 2, 3_000_000, _parts(2)).status == "duplicate"  # a re-send: no effect
    with pytest.raises(ConflictError):
        m.put_frame("a", 2, 3_000_000, _parts(2, "other bytes"))
    with pytest.raises(FrameOrderError, match="frame seq 3 of session 'a' arrives after seq 5"):
        m.put_frame("a", 3, 4_000_000, _parts(3))
    assert frames.store.find_frame("a", 3) is None  # refused before anything was stored
    assert m.ingest("a", 5) is False
    with pytest.raises(NotFoundError):
        m.ingest("a", 9)
    assert made[0].processed == [0, 1, 2, 5] and len(made) == 1
    np.testing.assert_array_equal(m.trajectory("a").t_ns, [1_000_000, 2_000_000, 3_000_000, 6_000_000])


def test_the_api_hooks_open_ingest_and_forget(frames: FrameStore) -> None:
    made: list[FakeEngine] = []
    m, _ = _manager(frames, made)
    m.session_created(frames.store.get_session("a", owner=None))
    assert m.live_sessions() == ["a"] and made[0].processed == []
    for s in (0, 4):  # the route stores, then tells the manager (which only queues the hand-over)
        frames.put_frame("a", s, s + 1, _parts(s))
        m.frame_committed("a", s)
    assert m.wait_handed_over("a", timeout=10)  # the drain runs in the background: let it reach seq 4
    frames.put_frame("a", 2, 3, _parts(2))  # stored after seq 4 without the in-order check
    with pytest.raises(FrameOrderError, match="frame seq 2 of session 'a' was stored after seq 4"):
        m.ingest("a", 2)
    m.frame_committed("a", 2)  # queued: refused in the background (logged), the ack is not affected
    m.frame_committed("a", 4)  # told twice: no effect
    assert m.wait_handed_over("a", timeout=10)
    assert made[0].processed == [0, 4]
    log = m.events("a")
    m.session_deleted("a")
    assert m.live_sessions() == [] and not made[0].alive
    assert m.events("a") is not log  # a deleted session's log is gone
    m.session_created(frames.store.get_session("b", owner=None))
    m.close()
    assert m.live_sessions() == [] and frames.store.latest_snapshot("b") is not None


def test_a_deleted_session_gets_no_worker_again_while_its_row_is_going(
    frames: FrameStore, caplog: pytest.LogCaptureFixture
) -> None:
    made: list[FakeEngine] = []
    m, _ = _manager(frames, made)
    _put(m, "a", 0, 1)
    m.session_deleted("a")  # the route tells the manager first, then deletes the rows
    assert m.live_sessions() == [] and not made[0].alive
    for call in (lambda: m.open("a"), lambda: m.status("a"), lambda: _put(m, "a", 2)):
        with pytest.raises(SessionDeletedError, match="session 'a' was deleted"):
            call()
    frames.put_frame("a", 3, 4_000_000, _parts(3))
    with caplog.at_level(logging.WARNING):
        m.frame_committed("a", 3)  # a frame that raced the deletion: dropped without a word
        assert m.wait_handed_over("a", timeout=10)
    assert len(made) == 1 and "not processed now" not in caplog.text
    frames.delete_session("a", owner=ANY_OWNER)
    m.maintain()  # the row is gone: the manager forgets the deletion
    with pytest.raises(NotFoundError, match="session 'a' not found") as e:
        m.open("a")
    assert type(e.value) is NotFoundError and len(made) == 1
    m.close()


def test_the_cap_evicts_the_least_recently_used_idle_session(frames: FrameStore) -> None:
    made: list[FakeEngine] = []
    m, clock = _manager(frames, made, max_live=2)
    _put(m, "a", 0)
    clock.t += 1
    _put(m, "b", 0)
    clock.t += 1
    m.open("c")
    assert sorted(m.live_sessions()) == ["b", "c"]
    snap = frames.store.latest_snapshot("a")
    assert snap is not None and snap.upto_seq == 0
    clock.t += 1
    _put(m, "a", 1)  # a comes back: b is now the least recently used
    assert sorted(m.live_sessions()) == ["a", "c"]
    restored = made[-1]
    assert restored.opened_with == frames.read_snapshot(snap)
    assert restored.processed == [0, 1]
    assert [e.id for e in m.events("a").after(0)] == [1, 2]  # the replayed event 1 is not repeated


def test_no_room_when_every_live_session_is_busy(frames: FrameStore) -> None:
    made: list[FakeEngine] = []
    m, _ = _manager(frames, made, max_live=1)
    m.open("a")
    made[0].hold = True
    _put(m, "a", 0)
    with pytest.raises(CapacityError, match="1 live sessions"):
        m.put_frame("b", 0, 1, _parts(0))
    assert frames.store.find_frame("b", 0) is None
    made[0].drain()
    _put(m, "b", 0)  # a is idle now: evicted
    assert m.live_sessions() == ["b"]


def test_a_frame_that_cannot_be_handed_over_stays_stored_and_is_logged_once(
    frames: FrameStore, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="slam_service.service.sessions")
    made: list[FakeEngine] = []
    m, _ = _manager(frames, made, max_live=1)
    m.open("a")
    made[0].hold = True
    _put(m, "a", 0)  # a is busy: b cannot open
    for s in range(3):  # what the route does: store, then queue the hand-over; never raises
        frames.put_frame("b", s, s + 1, _parts(s), in_order=True)
        m.frame_committed("b", s)
    assert m.wait_handed_over("b", timeout=10)
    deferred = [r for r in caplog.records if "is stored but not processed now" in r.getMessage()]
    assert len(deferred) == 1 and "frame 0" in deferred[0].getMessage()  # one line, not one per frame
    assert "1 live sessions" in deferred[0].getMessage() and deferred[0].exc_info is None
    assert [r.seq for r in frames.store.list_frames("b")] == [0, 1, 2]  # durable all the same
    made[0].drain()  # a is idle now: b's next frame evicts it and b's restore ingests every stored frame
    frames.put_frame("b", 3, 4, _parts(3), in_order=True)
    m.frame_committed("b", 3)
    assert m.wait_handed_over("b", timeout=10)
    assert m.live_sessions() == ["b"] and made[-1].processed == [0, 1, 2, 3]
    assert any("is live again; 3 frames" in r.getMessage() for r in caplog.records)
    m.close()


def test_in_order_puts_refuse_a_new_seq_below_the_latest(frames: FrameStore) -> None:
    for s in (0, 5):
        assert frames.put_frame("a", s, s + 1, _parts(s), in_order=True).status == "created"
    assert frames.put_frame("a", 0, 1, _parts(0), in_order=True).status == "duplicate"  # a re-send
    with pytest.raises(FrameOrderConflict, match="seq 3 of session 'a' arrives after seq 5") as e:
        frames.put_frame("a", 3, 4, _parts(3), in_order=True)
    assert (e.value.seq, e.value.latest_seq) == (3, 5)
    assert frames.store.find_frame("a", 3) is None
    assert not list(frames.data_dir.frames_dir("a").glob("0000000003.*"))  # nothing written either
    assert frames.put_frame("a", 6, 7, _parts(6), in_order=True).status == "created"  # gaps are fine


def test_concurrent_in_order_puts_commit_in_seq_order(frames: FrameStore) -> None:
    """Many threads put seqs of one session at once: whatever wins, the stored seqs only ever grow, so
    the order in which they were committed is the seq order (what the workers process)."""
    errors: list[Exception] = []

    def put(seq: int) -> None:
        try:
            frames.put_frame("a", seq, seq + 1, _parts(seq), in_order=True)
        except FrameOrderConflict as e:
            errors.append(e)

    threads = [threading.Thread(target=put, args=(s,)) for s in range(12)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    rows = frames.store.list_frames("a")  # in seq order
    committed = [r.committed_ns for r in rows]
    assert committed == sorted(committed)  # commit order is seq order
    assert len(rows) + len(errors) == 12 and rows[-1].seq == 11 and len(rows) >= 1


def test_idle_sessions_are_snapshotted_and_stopped(frames: FrameStore) -> None:
    made: list[FakeEngine] = []
    m, clock = _manager(frames, made, idle_timeout_s=10.0)
    _put(m, "a", 0, 1)
    clock.t += 5
    assert m.maintain().evicted == []
    made[0].hold = True
    _put(m, "a", 2)
    clock.t += 11
    assert m.maintain().evicted == []  # a frame is pending: not idle
    made[0].drain()
    report = m.maintain()
    assert report.evicted == ["a"] and m.live_sessions() == [] and not made[0].alive
    snap = frames.store.latest_snapshot("a")
    assert snap is not None and snap.upto_seq == 2


def test_a_dead_worker_is_restored_from_its_snapshot_and_the_later_frames(frames: FrameStore) -> None:
    made: list[FakeEngine] = []
    m, _ = _manager(frames, made)
    _put(m, "a", 0, 1, 2, 3, 4)
    assert m.snapshot("a").upto_seq == 4
    _put(m, "a", 5, 6, 7)
    made[0].kill()
    assert m.maintain().restarted == ["a"]
    second = made[1]
    assert json.loads(second.opened_with or b"")["upto"] == 4
    assert second.processed == list(range(8))
    # found dead on demand: the frame that found it is processed by the restored engine
    second.kill()
    _put(m, "a", 8)
    assert made[2].processed == list(range(9))
    ids = [e.id for e in m.events("a").after(0)]
    assert ids == list(range(1, 10))  # every event exactly once across three engines


def test_a_frame_its_engine_cannot_process_is_recorded_as_rejected_once(frames: FrameStore) -> None:
    made: list[FakeEngine] = []
    m, _ = _manager(frames, made)
    _put(m, "a", 0)
    assert (
        m.put_frame("a", 1, 2_000_000, {"image": b"undecodable 1", "depth": b"depth 1"}).status == "created"
    )
    _put(m, "a", 2)
    reason = "frame seq 1: fake: not a decodable image"
    assert frames.store.rejected_frames("a") == [RejectedFrame(1, reason)]
    errors = [e for e in m.events("a").after(0) if isinstance(e, FrameErrorEvent)]
    assert [(e.id, e.seq, e.message) for e in errors] == [(2, 1, reason)]
    # a restart replays the frame and its error: recorded once, in the event log once
    made[0].kill()
    assert m.maintain().restarted == ["a"]
    assert made[1].processed == [0, 1, 2]
    assert frames.store.rejected_frame_count("a") == 1 and frames.store.frame_count("a") == 3
    assert [e.id for e in m.events("a").after(0)] == [1, 2, 3]


def test_a_rejection_the_store_cannot_record_still_reaches_the_event_log(
    frames: FrameStore, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    def refuse(session_id: str, seq: int, reason: str) -> bool:
        raise StoreError("database is locked")

    made: list[FakeEngine] = []
    m, _ = _manager(frames, made)
    monkeypatch.setattr(frames.store, "reject_frame", refuse)
    with caplog.at_level(logging.WARNING, logger="slam_service.service.sessions"):
        m.put_frame("a", 0, 1_000_000, {"image": b"undecodable 0", "depth": b"depth 0"})
    assert [e.kind for e in m.events("a").after(0)] == ["frame_error"]
    assert "frame 0 rejected, not recorded: database is locked" in caplog.text


def test_a_session_whose_worker_keeps_dying_fails(frames: FrameStore) -> None:
    made: list[FakeEngine] = []
    m, clock = _manager(frames, made, max_restarts=2, restart_window_s=100.0)
    _put(m, "a", 0)
    for _ in range(2):
        made[-1].kill()
        clock.t += 1
        assert m.maintain().restarted == ["a"]
    made[-1].kill()
    assert m.maintain().failed == ["a"]
    assert frames.store.get_session("a", owner=None).state == "failed"
    with pytest.raises(SessionFailedError, match="failed"):
        m.estimate("a")
    # deaths spread out beyond the window do not count
    m2, clock2 = _manager(frames, made, max_restarts=1, restart_window_s=10.0)
    _put(m2, "b", 0)
    for _ in range(3):
        made[-1].kill()
        clock2.t += 11
        assert m2.maintain().restarted == ["b"]


def test_periodic_snapshots_keep_the_latest_two(frames: FrameStore) -> None:
    made: list[FakeEngine] = []
    m, _ = _manager(frames, made, snapshot_every=3, keep_snapshots=2)
    taken = []
    for s in range(10):
        _put(m, "a", s)
        if m.maintain().snapshotted:
            taken.append(s)
    assert taken == [2, 5, 8]
    kept = frames.store.list_snapshots("a")
    assert [k.upto_seq for k in kept] == [5, 8]
    on_disk = sorted(p.name for p in frames.data_dir.snapshots_dir("a").iterdir())
    assert on_disk == sorted(Path(k.path).name for k in kept)


def test_a_corrupt_snapshot_falls_back_to_the_previous_one(frames: FrameStore) -> None:
    made: list[FakeEngine] = []
    m, _ = _manager(frames, made)
    _put(m, "a", 0, 1)
    older = m.snapshot("a")
    _put(m, "a", 2, 3)
    newer = m.snapshot("a")
    frames.data_dir.resolve(newer.path).write_bytes(b"flipped bits")
    made[0].kill()
    m.maintain()
    assert made[1].opened_with == frames.read_snapshot(older)
    assert made[1].processed == [0, 1, 2, 3]


def test_shutdown_snapshots_every_live_session(frames: FrameStore) -> None:
    made: list[FakeEngine] = []
    with SessionManager(frames, engine_factory=lambda: FakeEngine(frames, made)) as m:
        _put(m, "a", 0)
        _put(m, "b", 0, 1)
    assert m.live_sessions() == [] and not any(e.alive for e in made)
    assert [frames.store.latest_snapshot(s).upto_seq for s in "ab"] == [0, 1]  # type: ignore[union-attr]


# --- a real worker killed with SIGKILL ----------------------------------------------------------------


@pytest.fixture(scope="module")
def sequence(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Trajectory]:
    out = tmp_path_factory.mktemp("sim") / "seq"
    cfg = SimulationConfig.model_validate(
        {
            "layout": "tum",
            "sensor": "rgbd",
            "duration_s": 1.5,
            "seed": 5,
            "camera": {"width": 320, "height": 240},
        }
    )
    simulate_sequence(cfg, out)
    with open_sequence(out) as seq:
        pipeline = SlamPipeline(sensor_setup(seq, "rgbd"))
        for f in seq.frame_list:
            pipeline.process(f)
    return out, pipeline.trajectory()


def _wait_dead(engine: LocalProcessEngine) -> None:
    """Until the killed worker has exited and its engine's reader has recorded why (no polling)."""
    assert engine.sentinel is not None and engine._reader is not None
    assert multiprocessing.connection.wait([engine.sentinel], timeout=60)
    engine._reader.join(timeout=60)
    assert not engine.alive


def test_sigkill_mid_stream_restores_the_uninterrupted_trajectory(
    tmp_path: Path, sequence: tuple[Path, Trajectory]
) -> None:
    seq_dir, reference = sequence
    fs = FrameStore.open(tmp_path / "data")
    made: list[LocalProcessEngine] = []

    def factory() -> LocalProcessEngine:
        made.append(LocalProcessEngine(fs.data_dir.root))
        return made[-1]

    with open_sequence(seq_dir) as seq:
        setup = SessionSetup(
            "rgbd", tuple(seq.cameras[:1]), (np.asarray(seq.T_b_c[0]),), float(seq.depth_scale or 1000.0)
        )
        fs.store.create_session("rgbd", setup.to_document(), owner_key_id=None, session_id="live")
        stream = [(f.seq, f.t_ns, {"image": f.image.load(), "depth": f.depth.load()}) for f in seq.frame_list]  # type: ignore[union-attr]
    n = len(stream)
    m = SessionManager(fs, engine_factory=factory)
    try:
        for s, t, parts in stream[:12]:
            m.put_frame("live", s, t, parts)
        m.wait_processed("live", 11, timeout=120)
        assert m.snapshot("live").upto_seq == 11
        for s, t, parts in stream[12:24]:
            m.put_frame("live", s, t, parts)
        first = made[0]
        assert first.pid is not None
        os.kill(first.pid, signal.SIGKILL)  # frames 12..23 are acknowledged, some not processed yet
        _wait_dead(first)
        for s, t, parts in stream[24:]:
            m.put_frame("live", s, t, parts)  # the first one finds the worker dead and restores the session
        status = m.wait_processed("live", n - 1, timeout=120)
        assert len(made) == 2 and made[1].pid != first.pid
        assert status.restore_check == "identical" and status.restored_upto_seq == 11
        got = m.trajectory("live")
        np.testing.assert_array_equal(got.t_ns, reference.t_ns)
        np.testing.assert_array_equal(got.poses, reference.poses)  # bit for bit (<< the 1 cm ATE bound)
        events = m.events("live").after(0)
        assert [e.id for e in events] == list(range(1, len(events) + 1))
        assert [e.seq for e in events if isinstance(e, PoseEvent)] == list(range(n))
        last_id = events[-1].id
        # now the whole server dies (no shutdown): a new manager restores from the store alone
        assert made[1].pid is not None
        os.kill(made[1].pid, signal.SIGKILL)
        _wait_dead(made[1])
    finally:
        for e in made:
            e.close()
    m2 = SessionManager(fs, engine_factory=factory)
    try:
        m2.wait_processed("live", timeout=120)
        np.testing.assert_array_equal(m2.trajectory("live").poses, reference.poses)
        assert m2.events("live").last_id == last_id  # the same ids, so Last-Event-ID still means the same
    finally:
        m2.shutdown()
        fs.close()


def test_a_batch_uploads_session_gets_a_worker_at_the_batch_priority(frames: FrameStore) -> None:
    op, _ = frames.store.create_operation("upload", {}, owner_key_id=None)
    frames.store.create_session("rgbd", SETUP.to_document(), owner_key_id=None, session_id=op.id)
    m = SessionManager(frames, worker_nice=12, batch_worker_nice=3, worker_background=False, warm_spares=0)
    try:
        live, batch = m.engine_for("a"), m.engine_for(op.id)  # engines built, no process started
        assert isinstance(live, LocalProcessEngine) and isinstance(batch, LocalProcessEngine)
        assert (live.nice, batch.nice) == (12, 3)
        assert live.background is batch.background is False and m.spares is None
        custom = SessionManager(frames, engine_factory=lambda: FakeEngine(frames, []), batch_worker_nice=3)
        assert isinstance(custom.engine_for(op.id), FakeEngine) and custom.spares is None  # the factory's
    finally:
        m.shutdown()
