"""The ``sessions`` table: one row per SLAM session, its sensor, setup JSON, owner and state."""

from __future__ import annotations

import json
import sqlite3
import uuid
from dataclasses import dataclass
from typing import Any, Literal, get_args

from slam_service.messages import SensorKind
from slam_service.service.store.database import Aggregate
from slam_service.service.store.errors import ConflictError, NotFoundError, StoreError, check_int
from slam_service.service.store.rows import OwnerFilter, json_dump, owner_clause, owner_text, record
from slam_service.service.store.schema import SESSION_ID_PATTERN

SessionState = Literal["open", "closed", "failed"]


@dataclass(frozen=True)
class SessionRecord:
    id: str
    owner_key_id: str | None
    sensor: SensorKind
    setup: dict[str, Any]
    state: SessionState
    created_ns: int
    updated_ns: int


def require_session(conn: sqlite3.Connection, session_id: str) -> str:
    """The session's state, or :class:`NotFoundError` (for the aggregates that belong to a session)."""
    row = conn.execute("SELECT state FROM sessions WHERE id = ?", (session_id,)).fetchone()
    if row is None:
        raise NotFoundError(f"session {session_id!r} not found")
    return str(row[0])


def require_open(conn: sqlite3.Connection, session_id: str, what: str) -> None:
    """:class:`ConflictError` unless the session is open (a closed session accepts no more ``what``)."""
    state = require_session(conn, session_id)
    if state != "open":
        raise ConflictError(f"session {session_id!r} is {state}: it accepts no more {what}")


def _session(row: sqlite3.Row) -> SessionRecord:
    return record(SessionRecord, row, setup=json.loads(row["setup_json"]))


class Sessions(Aggregate):
    """Sessions in ``db``, visible per owner (an API key id, ``None`` for open mode, or ``ANY_OWNER``)."""

    def create_session(
        self,
        sensor: SensorKind,
        setup: dict[str, Any],
        *,
        owner_key_id: str | None,
        session_id: str | None = None,
    ) -> SessionRecord:
        """A new ``open`` session owned by ``owner_key_id`` (``None`` in open mode)."""
        if sensor not in get_args(SensorKind):
            raise StoreError(f"sensor must be one of {', '.join(get_args(SensorKind))}, got {sensor!r}")
        sid = uuid.uuid4().hex if session_id is None else session_id
        if not SESSION_ID_PATTERN.fullmatch(sid):
            raise StoreError(f"session id must match {SESSION_ID_PATTERN.pattern}, got {sid!r}")
        setup_json = json_dump(setup, "session setup")
        now = self.db.now()
        with self.db.write() as conn:
            if conn.execute("SELECT 1 FROM sessions WHERE id = ?", (sid,)).fetchone() is not None:
                raise ConflictError(f"session {sid!r} already exists")
            conn.execute(
                "INSERT INTO sessions VALUES (?, ?, ?, ?, 'open', ?, ?)",
                (sid, owner_key_id, sensor, setup_json, now, now),
            )
        return SessionRecord(sid, owner_key_id, sensor, json.loads(setup_json), "open", now, now)

    def get_session(self, session_id: str, *, owner: OwnerFilter) -> SessionRecord:
        clause, params = owner_clause(owner)
        row = self.db.row(f"SELECT * FROM sessions WHERE id = ?{clause}", (session_id, *params))
        if row is None:
            raise NotFoundError(f"session {session_id!r} not found{owner_text(owner)}")
        return _session(row)

    def list_sessions(
        self, *, owner: OwnerFilter, state: SessionState | None = None, limit: int | None = None
    ) -> list[SessionRecord]:
        """Sessions of ``owner``, oldest first."""
        clause, params = owner_clause(owner)
        if state is not None:
            clause += " AND state = ?"
            params = (*params, state)
        lim = "" if limit is None else f" LIMIT {check_int(limit, 'limit')}"
        rows = self.db.rows(f"SELECT * FROM sessions WHERE 1{clause} ORDER BY created_ns, id{lim}", params)
        return [_session(r) for r in rows]

    def session_ids(self) -> set[str]:
        return {r[0] for r in self.db.rows("SELECT id FROM sessions")}

    def set_session_state(self, session_id: str, state: SessionState, *, owner: OwnerFilter) -> SessionRecord:
        if state not in get_args(SessionState):
            raise StoreError(
                f"session state must be one of {', '.join(get_args(SessionState))}, got {state!r}"
            )
        clause, params = owner_clause(owner)
        with self.db.write() as conn:
            cur = conn.execute(
                f"UPDATE sessions SET state = ?, updated_ns = ? WHERE id = ?{clause}",
                (state, self.db.now(), session_id, *params),
            )
            if cur.rowcount == 0:
                raise NotFoundError(f"session {session_id!r} not found{owner_text(owner)}")
        return self.get_session(session_id, owner=owner)

    def delete_session(self, session_id: str, *, owner: OwnerFilter) -> SessionRecord:
        """Delete the session's rows (frames, samples, snapshots cascade), then give their pages back to the
        file system (``Database.reclaim``); files.FrameStore removes files."""
        with self.db.write() as conn:
            record = self.get_session(session_id, owner=owner)
            conn.execute("DELETE FROM sessions WHERE id = ?", (session_id,))
        self.db.reclaim()
        return record
