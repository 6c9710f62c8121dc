"""slam_service.service.store: WAL and pragmas (read back by SQLite itself), migrations (no-op reopen,
upgrade, future and foreign databases), sessions with owner filters, frames' commit protocol, sample logs
(against numpy oracles and a hypothesis property), operations and idempotency keys, threads."""

from __future__ import annotations

import sqlite3
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from slam_service.service import store as store_module
from slam_service.service.store import (
    ANY_OWNER,
    SCHEMA_VERSION,
    ConflictError,
    FramePart,
    FrameRecord,
    Migration,
    NotFoundError,
    Store,
    StoreError,
)


class Clock:
    """A deterministic clock (ns) so that timestamps written by the store can be compared exactly."""

    def __init__(self, start: int = 1_700_000_000_000_000_000) -> None:
        self.now = start

    def __call__(self) -> int:
        self.now += 1000
        return self.now


@pytest.fixture
def store(tmp_path: Path) -> Iterator[Store]:
    s = Store(tmp_path / "slam.db", clock=Clock())
    yield s
    s.close()


def _frame(session_id: str, seq: int, sha: str = "ab" * 32, t_ns: int = 5) -> FrameRecord:
    return FrameRecord(session_id, seq, t_ns, sha, {"image": FramePart(f"f/{seq}.image.png", 3)})


# -- connection settings and schema ----------------------------------------------------------------------


def test_wal_mode_and_pragmas_are_set(store: Store) -> None:
    assert store.journal_mode() == "wal"
    with store.write() as conn:
        assert conn.execute("PRAGMA busy_timeout").fetchone()[0] == store.busy_timeout_ms
        assert conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
        assert conn.execute("PRAGMA foreign_keys").fetchone()[0] == 1
    # WAL is a property of the file: an unrelated connection sees it too.
    raw = sqlite3.connect(store.path)
    assert raw.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    tables = {r[0] for r in raw.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    raw.close()
    assert tables == {
        "schema_migrations",
        "sessions",
        "frames",
        "operations",
        "idempotency_keys",
        "api_keys",
        "snapshots",
        "imu_samples",
        "odometry_samples",
        "gps_samples",
    }


def test_each_thread_has_its_own_connection(store: Store) -> None:
    ids: list[int] = []
    barrier = threading.Barrier(3)

    def grab() -> None:
        with store.write() as conn:
            ids.append(id(conn))
        barrier.wait()  # all three threads (and their connections) are alive at once

    threads = [threading.Thread(target=grab) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    with store.write() as conn:
        ids.append(id(conn))
    assert len(set(ids)) == 4


def test_reopening_at_current_version_is_a_no_op(tmp_path: Path) -> None:
    path = tmp_path / "slam.db"
    with Store(path, clock=Clock(1)) as s:
        s.create_session("mono", {"k": 1}, owner_key_id=None)
        assert s.schema_version() == SCHEMA_VERSION
    before = path.read_bytes()  # the last close checkpointed the WAL into the file
    with Store(path, clock=Clock(10**18)) as s:
        assert s.schema_version() == SCHEMA_VERSION
        assert len(s.list_sessions(owner=ANY_OWNER)) == 1
    assert path.read_bytes() == before
    raw = sqlite3.connect(path)
    rows = raw.execute("SELECT version, applied_ns FROM schema_migrations").fetchall()
    raw.close()
    assert [v for v, _ in rows] == list(range(1, SCHEMA_VERSION + 1))
    assert all(t < 10**17 for _, t in rows)  # applied once, by the first clock


def test_pending_migrations_are_applied_on_open(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "slam.db"
    with Store(path) as s:
        sid = s.create_session("rgbd", {}, owner_key_id=None).id
    v2 = Migration(SCHEMA_VERSION + 1, "test table", ("CREATE TABLE extra (x INTEGER) STRICT",))
    monkeypatch.setattr(store_module, "MIGRATIONS", (*store_module.MIGRATIONS, v2))
    monkeypatch.setattr(store_module, "SCHEMA_VERSION", v2.version)
    with Store(path) as s:
        assert s.schema_version() == v2.version
        assert s.get_session(sid, owner=ANY_OWNER).sensor == "rgbd"
    raw = sqlite3.connect(path)
    assert raw.execute("SELECT COUNT(*) FROM extra").fetchone()[0] == 0
    versions = [r[0] for r in raw.execute("SELECT version FROM schema_migrations ORDER BY version")]
    assert versions == list(range(1, v2.version + 1))
    raw.close()


def test_a_version_1_frame_row_reads_as_a_whole_file_after_the_upgrade(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "slam.db"
    with monkeypatch.context() as m:
        m.setattr(store_module, "MIGRATIONS", store_module.MIGRATIONS[:1])
        m.setattr(store_module, "SCHEMA_VERSION", 1)
        with Store(path) as s:
            sid = s.create_session("rgbd", {}, owner_key_id=None).id
    raw = sqlite3.connect(path)
    raw.execute(
        "INSERT INTO frames VALUES (?, 0, 5, 'ab', 'f/0.image.png', 10, NULL, NULL, 'f/0.depth.png', 20, 7)",
        (sid,),
    )
    raw.commit()
    raw.close()
    with Store(path) as s:
        assert s.schema_version() == SCHEMA_VERSION >= 2
        assert s.get_frame(sid, 0).parts == {
            "image": FramePart("f/0.image.png", 10, 0),
            "depth": FramePart("f/0.depth.png", 20, 0),
        }


def test_database_from_a_future_version_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "slam.db"
    Store(path).close()
    raw = sqlite3.connect(path)
    raw.execute("INSERT INTO schema_migrations VALUES (?, 'from the future', 0)", (SCHEMA_VERSION + 1,))
    raw.commit()
    raw.close()
    with pytest.raises(
        StoreError, match=rf"schema version {SCHEMA_VERSION + 1}, newer than .* \({SCHEMA_VERSION}\)"
    ):
        Store(path)


def test_foreign_and_corrupt_files_are_refused(tmp_path: Path) -> None:
    foreign = tmp_path / "other.db"
    raw = sqlite3.connect(foreign)
    raw.execute("CREATE TABLE photos (x)")
    raw.close()
    with pytest.raises(StoreError, match=r"not a slam-service database.*photos"):
        Store(foreign)
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"this is not SQLite" * 100)
    with pytest.raises(StoreError, match=r"junk\.db"):
        Store(junk)
    with pytest.raises(StoreError, match="does not exist"):
        Store(tmp_path / "missing" / "slam.db")


def test_closed_store_refuses_calls(tmp_path: Path) -> None:
    s = Store(tmp_path / "slam.db")
    s.close()
    with pytest.raises(StoreError, match="closed"):
        s.list_sessions(owner=ANY_OWNER)


# -- sessions --------------------------------------------------------------------------------------------


def test_sessions_are_filtered_by_owner(store: Store) -> None:
    a = store.create_session("mono", {"cam": "a"}, owner_key_id="key_a")
    b = store.create_session("stereo", {"cam": "b"}, owner_key_id="key_b")
    o = store.create_session("rgbd", {}, owner_key_id=None)
    assert [s.id for s in store.list_sessions(owner="key_a")] == [a.id]
    assert [s.id for s in store.list_sessions(owner="key_b")] == [b.id]
    assert [s.id for s in store.list_sessions(owner=None)] == [o.id]
    assert [s.id for s in store.list_sessions(owner=ANY_OWNER)] == [a.id, b.id, o.id]
    assert store.get_session(a.id, owner="key_a") == a
    with pytest.raises(NotFoundError, match=rf"session '{b.id}' not found for API key 'key_a'"):
        store.get_session(b.id, owner="key_a")
    with pytest.raises(NotFoundError):
        store.get_session(a.id, owner=None)
    with pytest.raises(NotFoundError):
        store.delete_session(a.id, owner="key_b")
    with pytest.raises(NotFoundError):
        store.set_session_state(a.id, "closed", owner="key_b")
    assert store.get_session(a.id, owner=ANY_OWNER).state == "open"


def test_session_round_trip_state_and_delete_cascade(store: Store) -> None:
    setup = {"cameras": [{"model": "pinhole", "fx": 500.0}], "imu": None}
    s = store.create_session("mono-inertial", setup, owner_key_id="k")
    assert (s.sensor, s.setup, s.state, s.owner_key_id) == ("mono-inertial", setup, "open", "k")
    assert s.created_ns == s.updated_ns
    closed = store.set_session_state(s.id, "closed", owner="k")
    assert closed.state == "closed" and closed.updated_ns > s.updated_ns
    assert store.list_sessions(owner="k", state="open") == []
    store.set_session_state(s.id, "open", owner="k")
    store.commit_frame(_frame(s.id, 0))
    store.append_samples(s.id, "imu", [1, 2], np.zeros((2, 6)))
    store.commit_snapshot(s.id, 0, "p", 1, "00", lambda: None)
    op, _ = store.create_operation("upload", {}, owner_key_id="k", session_id=s.id)
    assert store.delete_session(s.id, owner="k").id == s.id
    with pytest.raises(NotFoundError):
        store.get_session(s.id, owner=ANY_OWNER)
    assert store.find_frame(s.id, 0) is None
    assert store.read_samples(s.id, "imu").t_ns.size == 0
    assert store.latest_snapshot(s.id) is None
    assert store.get_operation(op.id, owner="k").session_id is None  # ON DELETE SET NULL


def test_session_input_errors(store: Store) -> None:
    with pytest.raises(StoreError, match=r"sensor must be one of .*'lidar'"):
        store.create_session("lidar", {}, owner_key_id=None)  # type: ignore[arg-type]
    with pytest.raises(StoreError, match="session setup is not JSON-serialisable"):
        store.create_session("mono", {"fx": float("nan")}, owner_key_id=None)
    with pytest.raises(StoreError, match="session setup must be a JSON object"):
        store.create_session("mono", [1, 2], owner_key_id=None)  # type: ignore[arg-type]
    with pytest.raises(StoreError, match="session id must match"):
        store.create_session("mono", {}, owner_key_id=None, session_id="../escape")
    s = store.create_session("mono", {}, owner_key_id=None, session_id="fixed")
    with pytest.raises(ConflictError, match="session 'fixed' already exists"):
        store.create_session("mono", {}, owner_key_id=None, session_id="fixed")
    with pytest.raises(StoreError, match="session state must be one of"):
        store.set_session_state(s.id, "paused", owner=ANY_OWNER)  # type: ignore[arg-type]


# -- frames (the file side is tests/service/test_files.py) ----------------------------------------------


def test_commit_frame_is_idempotent_and_detects_conflicts(store: Store) -> None:
    s = store.create_session("mono", {}, owner_key_id=None)
    timings: dict[str, float] = {}
    status, rec = store.commit_frame(_frame(s.id, 7), timings=timings)
    assert status == "created" and rec.committed_ns > 0
    assert set(timings) == {"lock", "commit"} and all(v >= 0 for v in timings.values())
    status, again = store.commit_frame(_frame(s.id, 7))
    assert status == "duplicate" and again == rec
    with pytest.raises(ConflictError, match=rf"frame seq 7 of session '{s.id}' .*content sha256"):
        store.commit_frame(_frame(s.id, 7, sha="cd" * 32))
    with pytest.raises(ConflictError, match="t_ns 6 sent, 5 stored"):
        store.commit_frame(_frame(s.id, 7, t_ns=6))
    assert store.get_frame(s.id, 7) == rec
    assert store.frame_count(s.id) == 1 and store.last_frame_seq(s.id) == 7


def test_commit_frame_in_order_refuses_a_lower_seq(store: Store) -> None:
    s = store.create_session("mono", {}, owner_key_id=None)
    store.commit_frame(_frame(s.id, 5), in_order=True)
    with pytest.raises(store_module.FrameOrderConflict, match=r"seq 3 .* arrives after seq 5"):
        store.commit_frame(_frame(s.id, 3), in_order=True)
    assert store.commit_frame(_frame(s.id, 5), in_order=True)[0] == "duplicate"  # a re-send is no conflict
    assert store.commit_frame(_frame(s.id, 9), in_order=True)[0] == "created"  # gaps are fine
    assert store.commit_frame(_frame(s.id, 3))[0] == "created"  # without in_order: any free seq
    assert [f.seq for f in store.list_frames(s.id)] == [3, 5, 9]


def test_writers_of_one_process_queue_on_the_gate_not_on_sqlite_busy(tmp_path: Path) -> None:
    # busy_timeout 0: a writer that met SQLite's lock would fail at once with "database is locked";
    # one that waits on the process's gate instead goes through once the holder is done.
    a = Store(tmp_path / "slam.db", busy_timeout_ms=0)
    b = Store(tmp_path / "slam.db", busy_timeout_ms=0)
    sid = a.create_session("mono", {}, owner_key_id=None).id
    holding, release = threading.Event(), threading.Event()
    outcome: list[object] = []

    def hold() -> None:
        with a.write() as conn:
            conn.execute("UPDATE sessions SET updated_ns = updated_ns + 1")
            holding.set()
            release.wait(30)

    def put() -> None:
        try:
            outcome.append(b.commit_frame(_frame(sid, 0))[0])
        except StoreError as e:
            outcome.append(e)

    holder = threading.Thread(target=hold)
    holder.start()
    assert holding.wait(30)
    writer = threading.Thread(target=put)
    writer.start()
    writer.join(0.5)
    assert outcome == []  # still waiting for the holder
    release.set()
    holder.join(30)
    writer.join(30)
    assert outcome == ["created"]
    a.close()
    b.close()


def test_frames_need_an_open_existing_session(store: Store) -> None:
    with pytest.raises(NotFoundError, match="session 'nope' not found"):
        store.commit_frame(_frame("nope", 0))
    s = store.create_session("mono", {}, owner_key_id=None)
    store.set_session_state(s.id, "closed", owner=ANY_OWNER)
    with pytest.raises(ConflictError, match="is closed: it accepts no more frames"):
        store.commit_frame(_frame(s.id, 0))
    with pytest.raises(StoreError, match="frame seq must be an integer"):
        store.commit_frame(_frame(s.id, -1))


def test_list_frames_after_seq(store: Store) -> None:
    s = store.create_session("mono", {}, owner_key_id=None)
    for seq in (3, 0, 2, 10):
        store.commit_frame(_frame(s.id, seq))
    assert [f.seq for f in store.list_frames(s.id)] == [0, 2, 3, 10]
    assert [f.seq for f in store.list_frames(s.id, after_seq=2)] == [3, 10]
    assert [f.seq for f in store.list_frames(s.id, after_seq=0, limit=2)] == [2, 3]


# -- sample logs ------------------------------------------------------------------------------------------


def test_samples_round_trip_and_time_range(store: Store) -> None:
    s = store.create_session("mono-inertial", {}, owner_key_id=None)
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.integers(1, 5_000_000, 50)).astype(np.int64)
    v = rng.normal(size=(50, 6))
    assert store.append_samples(s.id, "imu", t, v) == store_module.AppendResult(50, 0)
    got = store.read_samples(s.id, "imu")
    np.testing.assert_array_equal(got.t_ns, t)
    np.testing.assert_array_equal(got.values, v)  # REAL is float64: exact
    window = store.read_samples(s.id, "imu", start_ns=int(t[10]), end_ns=int(t[19]))
    np.testing.assert_array_equal(window.t_ns, t[10:20])
    assert store.last_sample_ns(s.id, "imu") == t[-1]
    assert store.last_sample_ns(s.id, "gps") is None
    odo = store.read_samples(s.id, "odometry")
    assert odo.t_ns.shape == (0,) and odo.values.shape == (0, 2)


def test_resent_samples_are_duplicates_and_changed_ones_conflict(store: Store) -> None:
    s = store.create_session("mono", {}, owner_key_id=None)
    store.append_samples(s.id, "gps", [10, 20, 30], [[1, 2, 3, 0.5]] * 3)
    r = store.append_samples(s.id, "gps", [20, 30, 40], [[1, 2, 3, 0.5]] * 3)
    assert (r.appended, r.duplicates) == (1, 2)
    with pytest.raises(ConflictError, match=r"gps sample 0 .* t_ns 30 .*differs from the stored one"):
        store.append_samples(s.id, "gps", [30, 50], [[9, 2, 3, 0.5], [1, 2, 3, 0.5]])
    with pytest.raises(
        ConflictError, match=r"gps sample 0 .* t_ns 25 is not after the last stored sample \(40\)"
    ):
        store.append_samples(s.id, "gps", [25], [[1, 2, 3, 0.5]])
    np.testing.assert_array_equal(store.read_samples(s.id, "gps").t_ns, [10, 20, 30, 40])  # atomic: no 50


def test_sample_input_errors(store: Store) -> None:
    s = store.create_session("mono", {}, owner_key_id=None)
    with pytest.raises(StoreError, match=r"odometry sample 1 \(omega\) is not finite"):
        store.append_samples(s.id, "odometry", [1, 2], [[0.0, 0.0], [1.0, np.inf]])
    with pytest.raises(StoreError, match="must increase strictly: sample 2 has 2 after 5"):
        store.append_samples(s.id, "odometry", [1, 5, 2], np.zeros((3, 2)))
    with pytest.raises(StoreError, match=r"imu values must have shape \(2, 6\)"):
        store.append_samples(s.id, "imu", [1, 2], np.zeros((2, 3)))
    with pytest.raises(StoreError, match="integer array"):
        store.append_samples(s.id, "imu", [1.5], np.zeros((1, 6)))
    with pytest.raises(StoreError, match="sample stream must be one of"):
        store.append_samples(s.id, "lidar", [1], np.zeros((1, 1)))  # type: ignore[arg-type]
    with pytest.raises(NotFoundError):
        store.append_samples("nope", "imu", [1], np.zeros((1, 6)))
    assert store.append_samples(s.id, "odometry", [], []) == store_module.AppendResult(0, 0)
    assert store.read_samples(s.id, "odometry").t_ns.size == 0


@pytest.fixture(scope="module")
def shared_store(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Store]:
    s = Store(tmp_path_factory.mktemp("samples") / "slam.db")
    yield s
    s.close()


@settings(max_examples=60, deadline=None)
@given(
    steps=st.lists(st.integers(1, 10**9), min_size=1, max_size=40),
    cuts=st.lists(st.tuples(st.integers(0, 40), st.integers(0, 40)), min_size=1, max_size=8),
    seed=st.integers(0, 2**32 - 1),
)
def test_overlapping_batches_rebuild_the_series(
    shared_store: Store, steps: list[int], cuts: list[tuple[int, int]], seed: int
) -> None:
    """Property: any sequence of batches, each a contiguous window of one series sent in time order
    (re-sends included), stores exactly the union of the windows."""
    t = np.cumsum(steps).astype(np.int64)
    v = np.random.default_rng(seed).normal(size=(t.size, 2))
    s = shared_store.create_session("mono", {}, owner_key_id=None)
    hi_sent = 0
    for a, b in cuts:
        lo, hi = sorted((min(a, t.size), min(b, t.size)))
        lo = min(lo, hi_sent)  # a window starts at or before the end of what was sent: no gaps
        r = shared_store.append_samples(s.id, "odometry", t[lo:hi], v[lo:hi])
        assert r.appended == max(hi - hi_sent, 0) and r.duplicates == (hi - lo) - r.appended
        hi_sent = max(hi_sent, hi)
    got = shared_store.read_samples(s.id, "odometry")
    np.testing.assert_array_equal(got.t_ns, t[:hi_sent])
    np.testing.assert_array_equal(got.values, v[:hi_sent])


# -- operations and idempotency keys ------------------------------------------------------------------


def test_operation_life_cycle(store: Store) -> None:
    op, created = store.create_operation("upload", {"stage": "queued"}, owner_key_id="k")
    assert created and op.state == "pending" and not op.done and not op.cancel_requested
    s = store.create_session("rgbd", {}, owner_key_id="k")
    op = store.update_operation(
        op.id, state="running", metadata={"stage": "frames", "frames_done": 3}, session_id=s.id
    )
    assert (op.state, op.metadata, op.session_id) == ("running", {"stage": "frames", "frames_done": 3}, s.id)
    assert store.request_cancel(op.id, owner="k").cancel_requested
    with pytest.raises(NotFoundError, match="not found for API key 'other'"):
        store.request_cancel(op.id, owner="other")
    assert [o.id for o in store.list_operations(owner=ANY_OWNER, states=("pending", "running"))] == [op.id]
    done = store.finish_operation(op.id, "succeeded", response={"session_id": s.id})
    assert done.done and done.response == {"session_id": s.id} and done.error is None
    assert store.list_operations(owner=ANY_OWNER, states=("pending", "running")) == []
    with pytest.raises(ConflictError, match=rf"operation '{op.id}' is already done \(succeeded\)"):
        store.update_operation(op.id, metadata={})
    with pytest.raises(ConflictError):
        store.finish_operation(op.id, "failed", error={"message": "late"})
    assert store.request_cancel(op.id, owner="k").state == "succeeded"


def test_operation_input_errors(store: Store) -> None:
    op, _ = store.create_operation("upload", {}, owner_key_id=None)
    with pytest.raises(StoreError, match="'failed' needs an error"):
        store.finish_operation(op.id, "failed")
    with pytest.raises(StoreError, match="'succeeded' needs a response"):
        store.finish_operation(op.id, "succeeded")
    with pytest.raises(StoreError, match="use finish_operation"):
        store.update_operation(op.id, state="succeeded")  # type: ignore[arg-type]
    with pytest.raises(StoreError, match="operation metadata is not JSON-serialisable"):
        store.update_operation(op.id, metadata={"x": object()})
    with pytest.raises(NotFoundError, match="session 'gone' not found"):
        store.update_operation(op.id, session_id="gone")
    with pytest.raises(NotFoundError, match="session 'gone' not found"):
        store.create_operation("export", {}, owner_key_id=None, session_id="gone")
    with pytest.raises(NotFoundError, match="operation 'nope' not found"):
        store.get_operation("nope", owner=ANY_OWNER)
    assert store.finish_operation(op.id, "cancelled").state == "cancelled"


def test_idempotency_keys_replay_per_owner(store: Store) -> None:
    first, created = store.create_operation(
        "upload", {"n": 1}, owner_key_id="a", idempotency_key="K1", request_sha256="h1"
    )
    again, created_again = store.create_operation(
        "upload", {"n": 2}, owner_key_id="a", idempotency_key="K1", request_sha256="h1"
    )
    assert created and not created_again and again == first
    with pytest.raises(ConflictError, match=rf"idempotency key 'K1' was already used .*{first.id}"):
        store.create_operation("upload", {}, owner_key_id="a", idempotency_key="K1", request_sha256="h2")
    other, created_other = store.create_operation(
        "upload", {}, owner_key_id="b", idempotency_key="K1", request_sha256="h2"
    )
    assert created_other and other.id != first.id
    assert len(store.list_operations(owner=ANY_OWNER)) == 2  # the conflict created nothing
    assert store.prune_idempotency_keys(older_than_ns=other.created_ns) == 1  # a's key only
    _, created_after_prune = store.create_operation(
        "upload", {}, owner_key_id="a", idempotency_key="K1", request_sha256="h2"
    )
    assert created_after_prune


# -- snapshots and threads ------------------------------------------------------------------------------


def test_snapshots_replace_and_order(store: Store) -> None:
    s = store.create_session("mono", {}, owner_key_id=None)
    first, replaced = store.commit_snapshot(s.id, 10, "a.snap", 4, "aa", lambda: None)
    assert replaced is None
    store.commit_snapshot(s.id, 30, "c.snap", 4, "cc", lambda: None)
    second, replaced = store.commit_snapshot(s.id, 10, "b.snap", 5, "bb", lambda: None)
    assert replaced == first and second.path == "b.snap"
    assert [x.upto_seq for x in store.list_snapshots(s.id)] == [10, 30]
    latest = store.latest_snapshot(s.id)
    assert latest is not None and latest.path == "c.snap"
    assert store.delete_snapshot(s.id, 30).path == "c.snap"
    with pytest.raises(NotFoundError, match="snapshot upto_seq 30"):
        store.delete_snapshot(s.id, 30)


def test_concurrent_writers_and_readers(tmp_path: Path) -> None:
    s = Store(tmp_path / "slam.db")
    errors: list[BaseException] = []
    barrier = threading.Barrier(6)

    def work(i: int) -> None:
        try:
            barrier.wait()
            sid = s.create_session("mono", {"thread": i}, owner_key_id=f"k{i}").id
            for seq in range(20):
                s.commit_frame(_frame(sid, seq))
                s.list_sessions(owner=ANY_OWNER)
        except BaseException as e:  # collected: a thread's exception would otherwise be lost
            errors.append(e)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    sessions = s.list_sessions(owner=ANY_OWNER)
    assert sorted(x.setup["thread"] for x in sessions) == list(range(6))
    assert all(s.frame_count(x.id) == 20 for x in sessions)
    s.close()
