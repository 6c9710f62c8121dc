"""The ``snapshots`` table: a session's snapshot files (engine.ReplaySnapshot), one per ``upto_seq``."""

from __future__ import annotations

import sqlite3
from collections.abc import Callable
from dataclasses import dataclass

from slam_service.service.store.database import Aggregate
from slam_service.service.store.errors import NotFoundError, check_int
from slam_service.service.store.rows import record
from slam_service.service.store.sessions import require_session


@dataclass(frozen=True)
class SnapshotRecord:
    session_id: str
    upto_seq: int
    path: str  # relative to the data directory
    size: int
    sha256: str
    created_ns: int


def _snapshot(row: sqlite3.Row) -> SnapshotRecord:
    return record(SnapshotRecord, row)


class Snapshots(Aggregate):
    """The snapshot index in ``db`` (the files are files.FrameStore's)."""

    def commit_snapshot(
        self, session_id: str, upto_seq: int, path: str, size: int, sha256: str, publish: Callable[[], None]
    ) -> tuple[SnapshotRecord, SnapshotRecord | None]:
        """Record a snapshot (replacing one at the same ``upto_seq``); returns (new, replaced or None).

        ``publish()`` moves the fsynced file into place inside the transaction, as for frames. The caller
        deletes the replaced snapshot's file.
        """
        check_int(upto_seq, "snapshot upto_seq", -1)
        with self.db.write() as conn:
            require_session(conn, session_id)
            old = conn.execute(
                "SELECT * FROM snapshots WHERE session_id = ? AND upto_seq = ?", (session_id, upto_seq)
            ).fetchone()
            publish()
            now = self.db.now()
            conn.execute(
                "INSERT OR REPLACE INTO snapshots VALUES (?, ?, ?, ?, ?, ?)",
                (session_id, upto_seq, path, size, sha256, now),
            )
        return SnapshotRecord(session_id, upto_seq, path, size, sha256, now), (
            None if old is None else _snapshot(old)
        )

    def latest_snapshot(self, session_id: str) -> SnapshotRecord | None:
        row = self.db.row(
            "SELECT * FROM snapshots WHERE session_id = ? ORDER BY upto_seq DESC LIMIT 1", (session_id,)
        )
        return None if row is None else _snapshot(row)

    def list_snapshots(self, session_id: str) -> list[SnapshotRecord]:
        rows = self.db.rows("SELECT * FROM snapshots WHERE session_id = ? ORDER BY upto_seq", (session_id,))
        return [_snapshot(r) for r in rows]

    def delete_snapshot(self, session_id: str, upto_seq: int) -> SnapshotRecord:
        with self.db.write() as conn:
            row = conn.execute(
                "SELECT * FROM snapshots WHERE session_id = ? AND upto_seq = ?", (session_id, upto_seq)
            ).fetchone()
            if row is None:
                raise NotFoundError(f"snapshot upto_seq {upto_seq} of session {session_id!r} not found")
            conn.execute(
                "DELETE FROM snapshots WHERE session_id = ? AND upto_seq = ?", (session_id, upto_seq)
            )
        return _snapshot(row)
