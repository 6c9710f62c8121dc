"""service.store.database: the connection policy, read back from SQLite itself (WAL, pragmas), one
connection per thread, atomic re-entrant writes, autocommit statements, the writer gate; disk space
(incremental auto-vacuum: a deleted session's pages go back to the file system, an old file is converted)."""

from __future__ import annotations

import sqlite3
import threading
from pathlib import Path

import numpy as np
import pytest

from slam_service.service.store import ANY_OWNER, FramePart, FrameRecord, Store, StoreError
from slam_service.service.store.database import Database


def _frame(session_id: str, seq: int, sha: str = "ab" * 32, t_ns: int = 5) -> FrameRecord:
    return FrameRecord(session_id, seq, t_ns, sha, {"image": FramePart(f"f/{seq}.image.png", 3)})


def test_wal_mode_and_pragmas_are_set(db: Database) -> None:
    assert db.journal_mode() == "wal"
    with db.write() as conn:
        assert conn.execute("PRAGMA busy_timeout").fetchone()[0] == db.busy_timeout_ms
        assert conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
        assert conn.execute("PRAGMA foreign_keys").fetchone()[0] == 1
    # WAL is a property of the file: an unrelated connection sees it too.
    raw = sqlite3.connect(db.path)
    assert raw.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    tables = {r[0] for r in raw.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    raw.close()
    assert tables == {
        "schema_migrations",
        "sessions",
        "frames",
        "frame_rejections",
        "operations",
        "idempotency_keys",
        "api_keys",
        "snapshots",
        "imu_samples",
        "odometry_samples",
        "gps_samples",
    }


def test_each_thread_has_its_own_connection(db: Database) -> None:
    ids: list[int] = []
    barrier = threading.Barrier(3)

    def grab() -> None:
        with db.write() as conn:
            ids.append(id(conn))
        barrier.wait()  # all three threads (and their connections) are alive at once

    threads = [threading.Thread(target=grab) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    with db.write() as conn:
        ids.append(id(conn))
    assert len(set(ids)) == 4


def test_a_closed_database_refuses_calls(tmp_path: Path) -> None:
    d = Database(tmp_path / "slam.db")
    d.connection()
    d.close()
    with pytest.raises(StoreError, match="closed"):
        d.rows("SELECT 1")
    with pytest.raises(StoreError, match="closed"), d.write():
        pass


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


def test_a_write_is_atomic_and_nested_writes_join_it(db: Database) -> None:
    db.connection().execute("CREATE TABLE t (x INTEGER) STRICT")
    with pytest.raises(RuntimeError), db.write() as conn:
        conn.execute("INSERT INTO t VALUES (1)")
        with db.write() as inner:
            assert inner is conn  # the same transaction
            inner.execute("INSERT INTO t VALUES (2)")
        raise RuntimeError("abort")
    assert db.rows("SELECT COUNT(*) FROM t")[0][0] == 0  # both rolled back
    with db.write() as conn:
        conn.execute("INSERT INTO t VALUES (3)")
    assert [r[0] for r in db.rows("SELECT x FROM t")] == [3]
    with pytest.raises(StoreError, match="write failed"), db.write() as conn:
        conn.execute("INSERT INTO t VALUES ('text')")  # STRICT: an SQLite error, as a StoreError
    with pytest.raises(StoreError, match="query failed"):
        db.rows("SELECT * FROM missing")


def test_an_autocommit_statement_commits_alone_and_restores_full_sync(db: Database) -> None:
    db.connection().execute("CREATE TABLE t (x INTEGER) STRICT")
    timings: dict[str, float] = {}
    with db.autocommit(sync=False, timings=timings) as conn:
        assert conn.execute("PRAGMA synchronous").fetchone()[0] == 1  # NORMAL for this statement
        conn.execute("INSERT INTO t VALUES (1)")
        assert not conn.in_transaction  # committed by the statement itself
    assert set(timings) == {"lock", "commit"} and min(timings.values()) >= 0
    assert db.connection().execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL again
    other = sqlite3.connect(db.path)  # committed: another connection reads it
    assert other.execute("SELECT x FROM t").fetchall() == [(1,)]
    other.close()


# ------------------------------------------------------------------------------------------- disk space
def _fill(store: Store, n: int) -> str:
    """A session with ``n`` IMU samples (the store's largest rows per byte of request)."""
    sid = store.create_session("mono-inertial", {}, owner_key_id=None).id
    t = np.arange(n, dtype=np.int64) * 5_000_000
    store.append_samples(sid, "imu", t, np.tile([0.1, 0.2, 0.3, 0.0, 0.0, 9.81], (n, 1)))
    return sid


def test_a_new_database_is_in_incremental_auto_vacuum_mode(db: Database) -> None:
    assert db.auto_vacuum() == 2
    raw = sqlite3.connect(db.path)  # a property of the file, not of this connection
    assert raw.execute("PRAGMA auto_vacuum").fetchone()[0] == 2
    raw.close()


def test_deleting_a_session_gives_its_pages_back_and_slam_db_shrinks(tmp_path: Path) -> None:
    with Store(tmp_path / "slam.db") as s:
        keep = _fill(s, 1_000)
        sid = _fill(s, 100_000)
        s.db.rows("PRAGMA wal_checkpoint(TRUNCATE)")  # every page in slam.db itself
        full = (tmp_path / "slam.db").stat().st_size
        s.delete_session(sid, owner=ANY_OWNER)
        assert s.db.free_pages() == 0
        after = (tmp_path / "slam.db").stat().st_size
        assert len(s.read_samples(keep, "imu").t_ns) == 1_000
    # 100,000 rows of 8 numbers are several MiB; what is left is the schema and 1,000 rows
    assert full > 4 * 2**20 and after < full // 10


def test_a_database_made_without_auto_vacuum_is_converted_on_open_keeping_its_rows(tmp_path: Path) -> None:
    path = tmp_path / "slam.db"
    with Store(path) as s:
        sid = _fill(s, 2_000)
    raw = sqlite3.connect(path, isolation_level=None)
    raw.execute("PRAGMA auto_vacuum = NONE")
    raw.execute("VACUUM")
    assert raw.execute("PRAGMA auto_vacuum").fetchone()[0] == 0
    raw.close()
    with Store(path) as s:
        assert s.db.auto_vacuum() == 2
        assert len(s.read_samples(sid, "imu").t_ns) == 2_000
        s.delete_session(sid, owner=ANY_OWNER)
        assert s.db.free_pages() == 0


def test_no_reclaim_inside_a_write_transaction(tmp_path: Path) -> None:
    s = Store(tmp_path / "other.db")
    sid = _fill(s, 5_000)
    with s.write() as conn:
        conn.execute("DELETE FROM sessions WHERE id = ?", (sid,))
        assert s.db.reclaim() == 0  # it would hold the write lock for the whole vacuum
    assert s.db.free_pages() > 0
    assert s.db.reclaim() > 0 and s.db.free_pages() == 0
    s.close()
