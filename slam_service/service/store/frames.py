"""The ``frames`` table: the index of a session's frames, each part a span of its segment file
(:mod:`slam_service.service.segment`; the files themselves are :mod:`slam_service.service.files`')."""

from __future__ import annotations

import sqlite3
from dataclasses import dataclass
from typing import Literal

from slam_service.service.store.database import Aggregate
from slam_service.service.store.errors import (
    ConflictError,
    FrameOrderConflict,
    FrameTimeConflict,
    NotFoundError,
    StoreError,
    check_int,
)
from slam_service.service.store.rows import record
from slam_service.service.store.schema import FRAME_PARTS
from slam_service.service.store.sessions import require_session

PutStatus = Literal["created", "duplicate"]


@dataclass(frozen=True)
class FramePart:
    path: str  # relative to the data directory (data_dir.DataDir)
    size: int
    offset: int = 0  # of the part's first byte in the file (segment.py)


@dataclass(frozen=True)
class FrameRecord:
    session_id: str
    seq: int
    t_ns: int
    sha256: str  # files.content_sha256 of the parts
    parts: dict[str, FramePart]
    committed_ns: int = 0


@dataclass(frozen=True)
class RejectedFrame:
    """A stored frame its worker could not process (``reason`` says why); the trajectory leaves it out."""

    seq: int
    reason: str


def check_resend(stored: FrameRecord, new: FrameRecord) -> None:
    """Raise :class:`ConflictError` unless ``new`` is a re-send of ``stored`` (an idempotent PUT)."""
    problems = []
    if stored.t_ns != new.t_ns:
        problems.append(f"t_ns {new.t_ns} sent, {stored.t_ns} stored")
    if set(stored.parts) != set(new.parts):
        problems.append(f"parts {sorted(new.parts)} sent, {sorted(stored.parts)} stored")
    if stored.sha256 != new.sha256:
        problems.append(f"content sha256 {new.sha256[:16]}... sent, {stored.sha256[:16]}... stored")
    if problems:
        raise ConflictError(
            f"frame seq {stored.seq} of session {stored.session_id!r} is already stored with different "
            f"content ({'; '.join(problems)})"
        )


def _frame(row: sqlite3.Row) -> FrameRecord:
    parts = {
        p: FramePart(row[f"{p}_path"], row[f"{p}_bytes"], row[f"{p}_offset"])
        for p in FRAME_PARTS
        if row[f"{p}_path"] is not None
    }
    return record(FrameRecord, row, parts=parts)


class Frames(Aggregate):
    """The frame index in ``db``: a frame is committed once per (session, seq), in an open session."""

    def find_frame(self, session_id: str, seq: int) -> FrameRecord | None:
        row = self.db.row("SELECT * FROM frames WHERE session_id = ? AND seq = ?", (session_id, seq))
        return None if row is None else _frame(row)

    def get_frame(self, session_id: str, seq: int) -> FrameRecord:
        record = self.find_frame(session_id, seq)
        if record is None:
            raise NotFoundError(f"frame seq {seq} of session {session_id!r} not found")
        return record

    def commit_frame(
        self,
        frame: FrameRecord,
        *,
        in_order: bool = False,
        timings: dict[str, float] | None = None,
        sync: bool = True,
    ) -> tuple[PutStatus, FrameRecord]:
        """Insert ``frame`` unless its seq is taken; its files must already be durable and in place.

        Same content at a taken seq -> ``("duplicate", stored)``; other content -> :class:`ConflictError`.
        With ``in_order`` a new seq below the session's largest stored seq raises :class:`FrameOrderConflict`
        and a ``t_ns`` not after that seq's :class:`FrameTimeConflict` (both checked by the insert itself, so
        concurrent puts of one session commit in increasing seq and time order).
        The insert is one autocommit statement (``Database.autocommit``, which fills ``timings``).
        ``sync=False`` commits without the WAL fsync, for a frame whose segment record is already durable
        and re-indexed by recovery (segment.py).
        """
        check_int(frame.seq, "frame seq")
        check_int(frame.t_ns, "frame t_ns")
        if "image" not in frame.parts or not set(frame.parts) <= set(FRAME_PARTS):
            raise StoreError(
                f"frame parts must be 'image' plus optional 'right'/'depth', got {sorted(frame.parts)}"
            )
        cols = [frame.parts.get(p) for p in FRAME_PARTS]
        values = [v for c in cols for v in ((None, None, 0) if c is None else (c.path, c.size, c.offset))]
        taken = "seq >= ?" if in_order else "seq = ?"
        sid = frame.session_id
        # In order, the latest stored seq's stamp must also be before this one (the primary key finds it).
        later = (
            "AND NOT EXISTS (SELECT 1 FROM frames WHERE session_id = ? AND t_ns >= ? "
            "AND seq = (SELECT MAX(seq) FROM frames WHERE session_id = ?))"
            if in_order
            else ""
        )
        later_args = (sid, frame.t_ns, sid) if in_order else ()
        names = ", ".join(f"{p}_path, {p}_bytes, {p}_offset" for p in FRAME_PARTS)
        sql = (
            f"INSERT INTO frames (session_id, seq, t_ns, sha256, {names}, committed_ns) "
            f"SELECT ?, ?, ?, ?, {', '.join('?' * 3 * len(FRAME_PARTS))}, ? "
            "WHERE EXISTS (SELECT 1 FROM sessions WHERE id = ? AND state = 'open') "
            f"AND NOT EXISTS (SELECT 1 FROM frames WHERE session_id = ? AND {taken}) {later}"
        )
        try:
            with self.db.autocommit(sync=sync, timings=timings) as conn:
                now = frame.committed_ns or self.db.now()
                cur = conn.execute(
                    sql,
                    (
                        sid,
                        frame.seq,
                        frame.t_ns,
                        frame.sha256,
                        *values,
                        now,
                        sid,
                        sid,
                        frame.seq,
                        *later_args,
                    ),
                )
        except sqlite3.Error as e:
            raise StoreError(
                f"{self.db.path}: cannot insert frame seq {frame.seq} of session {sid!r}: {e}"
            ) from e
        if cur.rowcount == 1:
            return "created", FrameRecord(sid, frame.seq, frame.t_ns, frame.sha256, frame.parts, now)
        # Nothing inserted: say why (committed state, read after the fact).
        stored = self.find_frame(sid, frame.seq)
        if stored is not None:
            check_resend(stored, frame)
            return "duplicate", stored
        state = require_session(self.db.connection(), sid)
        if state != "open":
            raise ConflictError(f"session {sid!r} is {state}: it accepts no more frames")
        latest = self.last_frame_seq(sid)
        if in_order and latest is not None and frame.seq < latest:
            raise FrameOrderConflict(sid, frame.seq, latest)
        previous = None if latest is None or not in_order else self.find_frame(sid, latest)
        if previous is not None and frame.t_ns <= previous.t_ns:
            raise FrameTimeConflict(sid, frame.seq, frame.t_ns, previous.seq, previous.t_ns)
        raise StoreError(
            f"frame seq {frame.seq} of session {sid!r} was not stored (a concurrent change); retry"
        )

    def list_frames(
        self, session_id: str, *, after_seq: int = -1, limit: int | None = None
    ) -> list[FrameRecord]:
        """Frames with ``seq > after_seq`` in seq order (a worker's replay after a snapshot)."""
        lim = "" if limit is None else f" LIMIT {check_int(limit, 'limit')}"
        rows = self.db.rows(
            f"SELECT * FROM frames WHERE session_id = ? AND seq > ? ORDER BY seq{lim}",
            (session_id, after_seq),
        )
        return [_frame(r) for r in rows]

    def frame_count(self, session_id: str) -> int:
        return int(self.db.rows("SELECT COUNT(*) FROM frames WHERE session_id = ?", (session_id,))[0][0])

    def last_frame_seq(self, session_id: str) -> int | None:
        return self.db.rows("SELECT MAX(seq) FROM frames WHERE session_id = ?", (session_id,))[0][0]

    # -- frames rejected by their worker ----------------------------------------------------------------

    def reject_frame(self, session_id: str, seq: int, reason: str) -> bool:
        """Record that stored frame ``seq`` could not be processed, and why (a replay records it again:
        the first reason is kept). False when the frame is not stored (its session was deleted)."""
        check_int(seq, "frame seq")
        try:
            with self.db.autocommit() as conn:
                cur = conn.execute(
                    "INSERT OR IGNORE INTO frame_rejections (session_id, seq, reason, rejected_ns) "
                    "SELECT ?, ?, ?, ? WHERE EXISTS (SELECT 1 FROM frames WHERE session_id = ? AND seq = ?)",
                    (session_id, seq, str(reason), self.db.now(), session_id, seq),
                )
        except sqlite3.Error as e:
            raise StoreError(
                f"{self.db.path}: cannot record frame seq {seq} of session {session_id!r} as rejected: {e}"
            ) from e
        return cur.rowcount == 1 or self.find_frame(session_id, seq) is not None

    def rejected_frames(self, session_id: str, *, limit: int | None = None) -> list[RejectedFrame]:
        """The session's rejected frames in seq order (at most ``limit``)."""
        lim = "" if limit is None else f" LIMIT {check_int(limit, 'limit')}"
        rows = self.db.rows(
            f"SELECT seq, reason FROM frame_rejections WHERE session_id = ? ORDER BY seq{lim}", (session_id,)
        )
        return [RejectedFrame(int(r["seq"]), str(r["reason"])) for r in rows]

    def rejected_frame_count(self, session_id: str) -> int:
        row = self.db.row("SELECT COUNT(*) FROM frame_rejections WHERE session_id = ?", (session_id,))
        return 0 if row is None else int(row[0])
