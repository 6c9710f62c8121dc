"""The service's durable index: SQLite in WAL mode (DESIGN.md, "Process model").

- :mod:`.database`: the connection policy (connections per thread, WAL, the writer gate, transactions);
- :mod:`.schema`: the tables, as migrations applied on open;
- one module per aggregate, each with its records and its SQL: :mod:`.sessions`, :mod:`.frames`,
  :mod:`.samples`, :mod:`.operations` (with idempotency keys), :mod:`.api_keys`, :mod:`.snapshots`;
- :class:`Store`, the one object the rest of the service holds: all the aggregates over one database.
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
    FrameTimeConflict,
    NotFoundError,
    StoreError,
    check_int,
)
from slam_service.service.store.frames import (
    FramePart,
    FrameRecord,
    Frames,
    PutStatus,
    RejectedFrame,
    check_resend,
)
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
    "FrameTimeConflict",
    "Migration",
    "NotFoundError",
    "OperationRecord",
    "OperationState",
    "OwnerFilter",
    "PutStatus",
    "RejectedFrame",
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


class Store(Sessions, Frames, SampleLogs, Snapshots, Operations, ApiKeys):
    """The service database at ``path`` (created and migrated on open), the one object callers hold: the
    aggregates over one :class:`~.database.Database`. Each aggregate class holds only ``db``, so one
    instance of all of them is the store; their method names do not overlap (tests/service/store)."""

    def __init__(
        self, path: str | Path, *, busy_timeout_ms: int = 10_000, clock: Callable[[], int] = time.time_ns
    ) -> None:
        super().__init__(Database(path, busy_timeout_ms=busy_timeout_ms, clock=clock))
        self.path = self.db.path
        self.busy_timeout_ms = self.db.busy_timeout_ms
        self.write = self.db.write
        self.journal_mode = self.db.journal_mode
        self.schema_version = self.db.schema_version

    def close(self) -> None:
        """Close every thread's connection; later calls raise :class:`StoreError`."""
        self.db.close()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
