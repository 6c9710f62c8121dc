"""service.store.database: the connection policy, read back from SQLite itself (WAL, pragmas), one
connection per thread, atomic re-entrant writes, autocommit statements, the writer gate."""

from __future__ import annotations

import sqlite3
import threading
from pathlib import Path

import pytest

from slam_service.service.store import FramePart, FrameRecord, Store, StoreError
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
