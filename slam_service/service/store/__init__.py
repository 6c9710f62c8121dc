"""The service's durable index: SQLite in WAL mode (DESIGN.md, "Process model").

- :mod:`.database`: the connection policy (connections per thread, WAL, the writer gate, transactions);
- :mod:`.schema`: the tables, as migrations applied on open;
- one module per aggregate, each with its records and its SQL: :mod:`.sessions`, :mod:`.frames`,
  :mod:`.samples`, :mod:`.operations` (with idempotency keys), :mod:`.api_keys`, :mod:`.snapshots`;
- :class:`Store`, the one object the rest of the service holds: the aggregates over one database.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from slam_service.service.store.api_keys import ApiKeyRecord, ApiKeys
from slam_service.service.store.database import Database
from slam_service.service.store.errors import (
    ConflictError,
    FrameOrderConflict,
    NotFoundError,
    StoreError,
    check_int,
)
from slam_service.service.store.frames import FramePart, FrameRecord, Frames, PutStatus, check_resend
from slam_service.service.store.operations import DONE_STATES, OperationRecord, Operations, OperationState
from slam_service.service.store.rows import ANY_OWNER, OwnerFilter
from slam_service.service.store.samples import AppendResult, SampleLogs, Samples, SampleStream
from slam_service.service.store.schema import (
    FRAME_PARTS,
    MIGRATIONS,
    SAMPLE_COLUMNS,
    SCHEMA_VERSION,
    SESSION_ID_PATTERN,
    Migration,
)
from slam_service.service.store.sessions import SessionRecord, Sessions, SessionState
from slam_service.service.store.snapshots import SnapshotRecord, Snapshots

__all__ = [
    "ANY_OWNER",
    "DONE_STATES",
    "FRAME_PARTS",
    "MIGRATIONS",
    "SAMPLE_COLUMNS",
    "SCHEMA_VERSION",
    "SESSION_ID_PATTERN",
    "ApiKeyRecord",
    "AppendResult",
    "ConflictError",
    "FrameOrderConflict",
    "FramePart",
    "FrameRecord",
    "Migration",
    "NotFoundError",
    "OperationRecord",
    "OperationState",
    "OwnerFilter",
    "PutStatus",
    "SampleStream",
    "Samples",
    "SessionRecord",
    "SessionState",
    "SnapshotRecord",
    "Store",
    "StoreError",
    "check_int",
    "check_resend",
]


class Store:
    """The service database at ``path`` (created and migrated on open): its aggregates over one
    :class:`~.database.Database`. Each aggregate is an attribute (``store.frames``...), and its methods
    are the store's too (``store.commit_frame``), the names every caller uses."""

    def __init__(
        self, path: str | Path, *, busy_timeout_ms: int = 10_000, clock: Callable[[], int] = time.time_ns
    ) -> None:
        self.db = Database(path, busy_timeout_ms=busy_timeout_ms, clock=clock)
        self.path = self.db.path
        self.busy_timeout_ms = self.db.busy_timeout_ms
        self.write = self.db.write
        self.journal_mode = self.db.journal_mode
        self.schema_version = self.db.schema_version

        self.sessions = Sessions(self.db)
        self.create_session = self.sessions.create_session
        self.get_session = self.sessions.get_session
        self.list_sessions = self.sessions.list_sessions
        self.session_ids = self.sessions.session_ids
        self.set_session_state = self.sessions.set_session_state
        self.delete_session = self.sessions.delete_session

        self.frames = Frames(self.db)
        self.find_frame = self.frames.find_frame
        self.get_frame = self.frames.get_frame
        self.commit_frame = self.frames.commit_frame
        self.list_frames = self.frames.list_frames
        self.frame_count = self.frames.frame_count
        self.last_frame_seq = self.frames.last_frame_seq

        self.samples = SampleLogs(self.db)
        self.append_samples = self.samples.append_samples
        self.read_samples = self.samples.read_samples
        self.last_sample_ns = self.samples.last_sample_ns

        self.snapshots = Snapshots(self.db)
        self.commit_snapshot = self.snapshots.commit_snapshot
        self.latest_snapshot = self.snapshots.latest_snapshot
        self.list_snapshots = self.snapshots.list_snapshots
        self.delete_snapshot = self.snapshots.delete_snapshot

        self.operations = Operations(self.db)
        self.create_operation = self.operations.create_operation
        self.get_operation = self.operations.get_operation
        self.list_operations = self.operations.list_operations
        self.update_operation = self.operations.update_operation
        self.finish_operation = self.operations.finish_operation
        self.request_cancel = self.operations.request_cancel
        self.prune_idempotency_keys = self.operations.prune_idempotency_keys

        self.api_keys = ApiKeys(self.db)
        self.insert_api_key = self.api_keys.insert_api_key
        self.get_api_key = self.api_keys.get_api_key
        self.api_keys_by_lookup = self.api_keys.api_keys_by_lookup
        self.list_api_keys = self.api_keys.list_api_keys
        self.api_key_count = self.api_keys.api_key_count
        self.revoke_api_key = self.api_keys.revoke_api_key

    def close(self) -> None:
        """Close every thread's connection; later calls raise :class:`StoreError`."""
        self.db.close()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
