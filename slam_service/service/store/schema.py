"""The database schema: its tables, as migrations applied in order on open (DESIGN.md, "Process model").

Tables: ``sessions``, ``frames`` (the index of the frame segments written by :mod:`..files`) with
``frame_rejections`` (stored frames their worker could not process),
``operations``, ``idempotency_keys``, ``api_keys`` (hashes only, see :mod:`...keys`), ``snapshots`` and
the sample logs ``imu_samples`` / ``odometry_samples`` / ``gps_samples``, plus ``schema_migrations`` (one
row per applied migration; the schema version is its largest ``version``).

Timestamps are ``int`` nanoseconds (DESIGN.md, "Conventions"): ``*_ns`` columns are Unix time from the
store's clock, ``t_ns`` are sensor timestamps.
"""

from __future__ import annotations

import re
import sqlite3
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Final

from slam_service.service.store.errors import StoreError

if TYPE_CHECKING:
    from slam_service.service.store.database import Database

FRAME_PARTS: Final = ("image", "right", "depth")
SAMPLE_COLUMNS: Final[Mapping[str, tuple[str, ...]]] = {
    "imu": ("gx", "gy", "gz", "ax", "ay", "az"),  # rad/s, m/s^2 in B (messages.ImuSample)
    "odometry": ("v", "omega"),  # m/s, rad/s (messages.OdometrySample)
    "gps": ("x", "y", "z", "sigma"),  # p_w [m], sigma [m] (messages.GpsSample)
}
SESSION_ID_PATTERN: Final = re.compile(r"[A-Za-z0-9_-]{1,64}")  # also a directory name (data_dir.DataDir)

# Each migration is a list of statements applied in one transaction; never edit a released one, append.
_V1: Final = (
    """CREATE TABLE sessions (
        id TEXT PRIMARY KEY,
        owner_key_id TEXT,
        sensor TEXT NOT NULL,
        setup_json TEXT NOT NULL,
        state TEXT NOT NULL CHECK (state IN ('open', 'closed', 'failed')),
        created_ns INTEGER NOT NULL,
        updated_ns INTEGER NOT NULL
    ) STRICT""",
    "CREATE INDEX sessions_by_owner ON sessions (owner_key_id, created_ns)",
    """CREATE TABLE frames (
        session_id TEXT NOT NULL REFERENCES sessions (id) ON DELETE CASCADE,
        seq INTEGER NOT NULL CHECK (seq >= 0),
        t_ns INTEGER NOT NULL,
        sha256 TEXT NOT NULL,
        image_path TEXT NOT NULL,
        image_bytes INTEGER NOT NULL,
        right_path TEXT,
        right_bytes INTEGER,
        depth_path TEXT,
        depth_bytes INTEGER,
        committed_ns INTEGER NOT NULL,
        PRIMARY KEY (session_id, seq)
    ) STRICT, WITHOUT ROWID""",
    """CREATE TABLE operations (
        id TEXT PRIMARY KEY,
        kind TEXT NOT NULL,
        owner_key_id TEXT,
        session_id TEXT REFERENCES sessions (id) ON DELETE SET NULL,
        state TEXT NOT NULL CHECK (state IN ('pending', 'running', 'succeeded', 'failed', 'cancelled')),
        metadata_json TEXT NOT NULL,
        response_json TEXT,
        error_json TEXT,
        cancel_requested INTEGER NOT NULL DEFAULT 0,
        created_ns INTEGER NOT NULL,
        updated_ns INTEGER NOT NULL
    ) STRICT""",
    "CREATE INDEX operations_by_owner ON operations (owner_key_id, created_ns)",
    "CREATE INDEX operations_by_state ON operations (state)",
    """CREATE TABLE idempotency_keys (
        owner TEXT NOT NULL,
        key TEXT NOT NULL,
        request_sha256 TEXT NOT NULL,
        operation_id TEXT NOT NULL REFERENCES operations (id) ON DELETE CASCADE,
        created_ns INTEGER NOT NULL,
        PRIMARY KEY (owner, key)
    ) STRICT, WITHOUT ROWID""",
    """CREATE TABLE api_keys (
        id TEXT PRIMARY KEY,
        name TEXT NOT NULL,
        lookup TEXT NOT NULL,
        kdf TEXT NOT NULL,
        salt BLOB NOT NULL,
        hash BLOB NOT NULL,
        created_ns INTEGER NOT NULL,
        revoked_ns INTEGER
    ) STRICT""",
    "CREATE INDEX api_keys_by_lookup ON api_keys (lookup)",
    """CREATE TABLE snapshots (
        session_id TEXT NOT NULL REFERENCES sessions (id) ON DELETE CASCADE,
        upto_seq INTEGER NOT NULL,
        path TEXT NOT NULL,
        size INTEGER NOT NULL,
        sha256 TEXT NOT NULL,
        created_ns INTEGER NOT NULL,
        PRIMARY KEY (session_id, upto_seq)
    ) STRICT, WITHOUT ROWID""",
    *(
        f"""CREATE TABLE {stream}_samples (
            session_id TEXT NOT NULL REFERENCES sessions (id) ON DELETE CASCADE,
            t_ns INTEGER NOT NULL,
            {", ".join(f"{c} REAL NOT NULL" for c in cols)},
            PRIMARY KEY (session_id, t_ns)
        ) STRICT, WITHOUT ROWID"""
        for stream, cols in SAMPLE_COLUMNS.items()
    ),
)


@dataclass(frozen=True)
class Migration:
    version: int
    description: str
    statements: tuple[str, ...]


# A frame part is a span of a file: its session's segment (segment.py) since v2; a v1 row (a file per part)
# reads as the whole file, offset 0.
_V2: Final = tuple(
    f"ALTER TABLE frames ADD COLUMN {p}_offset INTEGER NOT NULL DEFAULT 0" for p in FRAME_PARTS
)

# Frames acknowledged and then rejected by their worker (not decodable...): listed, never silently absent.
_V3: Final = (
    """CREATE TABLE frame_rejections (
        session_id TEXT NOT NULL,
        seq INTEGER NOT NULL,
        reason TEXT NOT NULL,
        rejected_ns INTEGER NOT NULL,
        PRIMARY KEY (session_id, seq),
        FOREIGN KEY (session_id, seq) REFERENCES frames (session_id, seq) ON DELETE CASCADE
    ) STRICT, WITHOUT ROWID""",
)

MIGRATIONS: Final = (
    Migration(1, "initial schema", _V1),
    Migration(2, "frame parts as spans of a segment file", _V2),
    Migration(3, "frames rejected by their worker", _V3),
)
SCHEMA_VERSION: Final = MIGRATIONS[-1].version


def schema_version(db: Database) -> int:
    """The largest applied migration (0 for an empty database)."""
    if db.row("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'schema_migrations'") is None:
        return 0
    row = db.row("SELECT MAX(version) FROM schema_migrations")
    return int(row[0]) if row is not None and row[0] is not None else 0


def migrate(db: Database) -> None:
    """Put the file in incremental auto-vacuum mode (:func:`incremental_auto_vacuum`), then apply pending
    migrations; a database at the current version, in that mode, is not written at all."""
    version = _check_version(db)
    incremental_auto_vacuum(db)
    if version == SCHEMA_VERSION:
        return
    with db.write() as conn:
        current = _check_version(db)  # another process may have migrated meanwhile
        conn.execute(
            "CREATE TABLE IF NOT EXISTS schema_migrations (version INTEGER PRIMARY KEY, "
            "description TEXT NOT NULL, applied_ns INTEGER NOT NULL) STRICT"
        )
        for m in MIGRATIONS:
            if m.version > current:
                for statement in m.statements:
                    conn.execute(statement)
                conn.execute(
                    "INSERT INTO schema_migrations VALUES (?, ?, ?)", (m.version, m.description, db.now())
                )


def incremental_auto_vacuum(db: Database) -> bool:
    """Switch the file to ``auto_vacuum = INCREMENTAL`` unless it is already; returns whether it was switched.

    SQLite applies the mode only to a file without tables, or through a ``VACUUM``, which rewrites the
    whole file (instant for a new database; for one made by an earlier slam-service, once, on open). It is
    not a numbered migration: the mode is a property of the file, read back here on every open, and a
    slam-service without this step reads such a file unchanged."""
    if db.auto_vacuum() == 2:
        return False
    with db.autocommit() as conn:
        try:
            conn.execute("PRAGMA auto_vacuum = INCREMENTAL")
            conn.execute("VACUUM")
        except sqlite3.Error as e:
            raise StoreError(f"{db.path}: cannot switch to incremental auto-vacuum: {e}") from e
    mode = db.auto_vacuum()
    if mode != 2:
        raise StoreError(
            f"{db.path}: SQLite kept auto_vacuum = {mode} after VACUUM (expected 2, incremental)"
        )
    return True


def _check_version(db: Database) -> int:
    version = schema_version(db)
    if version > SCHEMA_VERSION:
        raise StoreError(
            f"{db.path} is at schema version {version}, newer than this slam-service supports "
            f"({SCHEMA_VERSION}): upgrade slam-service or use a database of this version"
        )
    if version == 0:
        tables = [r[0] for r in db.rows("SELECT name FROM sqlite_master WHERE type = 'table'")]
        if tables:
            raise StoreError(
                f"{db.path} is not a slam-service database (no schema_migrations table; "
                f"tables: {', '.join(sorted(tables))})"
            )
    return version
