"""The ``operations`` table (long-running requests: a batch upload, an export) and the
``idempotency_keys`` that make a retried request find the operation its first attempt created."""

from __future__ import annotations

import json
import sqlite3
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final, Literal

from slam_service.service.store.database import Aggregate
from slam_service.service.store.errors import ConflictError, NotFoundError, StoreError
from slam_service.service.store.rows import (
    ANY_OWNER,
    OwnerFilter,
    json_dump,
    json_load,
    owner_clause,
    owner_text,
    record,
)
from slam_service.service.store.sessions import require_session

OperationState = Literal["pending", "running", "succeeded", "failed", "cancelled"]
DONE_STATES: Final = frozenset({"succeeded", "failed", "cancelled"})


@dataclass(frozen=True)
class OperationRecord:
    id: str
    kind: str
    owner_key_id: str | None
    session_id: str | None
    state: OperationState
    metadata: dict[str, Any]
    response: dict[str, Any] | None
    error: dict[str, Any] | None
    cancel_requested: bool
    created_ns: int
    updated_ns: int

    @property
    def done(self) -> bool:
        return self.state in DONE_STATES


def _operation(row: sqlite3.Row) -> OperationRecord:
    return record(
        OperationRecord,
        row,
        metadata=json.loads(row["metadata_json"]),
        response=json_load(row["response_json"]),
        error=json_load(row["error_json"]),
        cancel_requested=bool(row["cancel_requested"]),
    )


class Operations(Aggregate):
    """Operations in ``db``, visible per owner; an unfinished one is updated, a finished one is final."""

    def create_operation(
        self,
        kind: str,
        metadata: dict[str, Any],
        *,
        owner_key_id: str | None,
        session_id: str | None = None,
        idempotency_key: str | None = None,
        request_sha256: str | None = None,
    ) -> tuple[OperationRecord, bool]:
        """A new ``pending`` operation, or with an idempotency key already used by this owner its operation.

        Returns ``(operation, created)``. The same key with a different ``request_sha256`` (another
        request body) is a :class:`ConflictError`.
        """
        if not kind:
            raise StoreError("operation kind must be a non-empty string")
        metadata_json = json_dump(metadata, "operation metadata")
        if (idempotency_key is None) != (request_sha256 is None):
            raise StoreError("idempotency_key and request_sha256 go together")
        if idempotency_key is not None and not 1 <= len(idempotency_key) <= 255:
            raise StoreError(f"idempotency key must be 1 to 255 characters, got {len(idempotency_key)}")
        now = self.db.now()
        op_id = uuid.uuid4().hex
        with self.db.write() as conn:
            if idempotency_key is not None:
                row = conn.execute(
                    "SELECT request_sha256, operation_id FROM idempotency_keys WHERE owner = ? AND key = ?",
                    (owner_key_id or "", idempotency_key),
                ).fetchone()
                if row is not None:
                    if row[0] != request_sha256:
                        raise ConflictError(
                            f"idempotency key {idempotency_key!r} was already used for a different request "
                            f"(operation {row[1]})"
                        )
                    return self.get_operation(row[1], owner=ANY_OWNER), False
            if session_id is not None:
                require_session(conn, session_id)
            conn.execute(
                "INSERT INTO operations VALUES (?, ?, ?, ?, 'pending', ?, NULL, NULL, 0, ?, ?)",
                (op_id, kind, owner_key_id, session_id, metadata_json, now, now),
            )
            if idempotency_key is not None:
                conn.execute(
                    "INSERT INTO idempotency_keys VALUES (?, ?, ?, ?, ?)",
                    (owner_key_id or "", idempotency_key, request_sha256, op_id, now),
                )
        return self.get_operation(op_id, owner=ANY_OWNER), True

    def get_operation(self, op_id: str, *, owner: OwnerFilter) -> OperationRecord:
        clause, params = owner_clause(owner)
        row = self.db.row(f"SELECT * FROM operations WHERE id = ?{clause}", (op_id, *params))
        if row is None:
            raise NotFoundError(f"operation {op_id!r} not found{owner_text(owner)}")
        return _operation(row)

    def session_operation(self, session_id: str, kind: str) -> OperationRecord | None:
        """The newest operation of ``kind`` on the session (an upload's session, the finish of one), or None."""
        row = self.db.row(
            "SELECT * FROM operations WHERE session_id = ? AND kind = ? ORDER BY created_ns DESC, id LIMIT 1",
            (session_id, kind),
        )
        return None if row is None else _operation(row)

    def list_operations(
        self, *, owner: OwnerFilter, states: Sequence[OperationState] | None = None
    ) -> list[OperationRecord]:
        """Operations of ``owner`` (optionally only in ``states``), oldest first; on restart the service
        resumes ``list_operations(owner=ANY_OWNER, states=("pending", "running"))``."""
        clause, params = owner_clause(owner)
        if states is not None:
            clause += f" AND state IN ({', '.join('?' * len(states))})"
            params = (*params, *states)
        rows = self.db.rows(f"SELECT * FROM operations WHERE 1{clause} ORDER BY created_ns, id", params)
        return [_operation(r) for r in rows]

    def update_operation(
        self,
        op_id: str,
        *,
        state: Literal["pending", "running"] | None = None,
        metadata: dict[str, Any] | None = None,
        session_id: str | None = None,
    ) -> OperationRecord:
        """Progress of an unfinished operation: its state, its whole metadata, the session it created."""
        if state is not None and state not in ("pending", "running"):
            raise StoreError(
                f"update_operation sets 'pending' or 'running', got {state!r}: use finish_operation"
            )
        sets: list[str] = ["updated_ns = ?"]
        params: list[Any] = [self.db.now()]
        for column, value in (
            ("state", state),
            ("metadata_json", None if metadata is None else json_dump(metadata, "operation metadata")),
            ("session_id", session_id),
        ):
            if value is not None:
                sets.append(f"{column} = ?")
                params.append(value)
        with self.db.write() as conn:
            self._require_unfinished(op_id)
            if session_id is not None:
                require_session(conn, session_id)
            conn.execute(f"UPDATE operations SET {', '.join(sets)} WHERE id = ?", (*params, op_id))
        return self.get_operation(op_id, owner=ANY_OWNER)

    def finish_operation(
        self,
        op_id: str,
        state: Literal["succeeded", "failed", "cancelled"],
        *,
        response: dict[str, Any] | None = None,
        error: dict[str, Any] | None = None,
    ) -> OperationRecord:
        """Mark an operation done: ``succeeded`` with a response, ``failed`` with an error, or ``cancelled``."""
        if state not in DONE_STATES:
            raise StoreError(f"finish_operation state must be one of {sorted(DONE_STATES)}, got {state!r}")
        if state == "succeeded" and (response is None or error is not None):
            raise StoreError(f"operation {op_id!r}: 'succeeded' needs a response and no error")
        if state == "failed" and (error is None or response is not None):
            raise StoreError(f"operation {op_id!r}: 'failed' needs an error and no response")
        response_json = None if response is None else json_dump(response, "operation response")
        error_json = None if error is None else json_dump(error, "operation error")
        with self.db.write() as conn:
            self._require_unfinished(op_id)
            conn.execute(
                "UPDATE operations SET state = ?, response_json = ?, error_json = ?, updated_ns = ? WHERE id = ?",
                (state, response_json, error_json, self.db.now(), op_id),
            )
        return self.get_operation(op_id, owner=ANY_OWNER)

    def _require_unfinished(self, op_id: str) -> OperationRecord:
        op = self.get_operation(op_id, owner=ANY_OWNER)
        if op.done:
            raise ConflictError(f"operation {op_id!r} is already done ({op.state})")
        return op

    def request_cancel(self, op_id: str, *, owner: OwnerFilter) -> OperationRecord:
        """Set ``cancel_requested`` (the runner polls it); cancelling a finished operation changes nothing."""
        with self.db.write() as conn:
            op = self.get_operation(op_id, owner=owner)
            if not op.done:
                conn.execute(
                    "UPDATE operations SET cancel_requested = 1, updated_ns = ? WHERE id = ?",
                    (self.db.now(), op_id),
                )
        return self.get_operation(op_id, owner=owner)

    def prune_idempotency_keys(self, older_than_ns: int) -> int:
        """Forget idempotency keys created before ``older_than_ns``; returns how many."""
        with self.db.write() as conn:
            return conn.execute(
                "DELETE FROM idempotency_keys WHERE created_ns < ?", (older_than_ns,)
            ).rowcount
