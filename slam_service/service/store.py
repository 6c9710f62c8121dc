"""The service's durable index: SQLite in WAL mode (issue 3, "Embedded default"; DESIGN.md, "Durability").

Tables: ``sessions``, ``frames`` (the index of the frame segments written by :mod:`.files`), ``operations``,
``idempotency_keys``, ``api_keys`` (hashes only, see :mod:`.keys`), ``snapshots`` and the sample logs
``imu_samples`` / ``odometry_samples`` / ``gps_samples``, plus ``schema_migrations`` (one row per applied
migration; the schema version is its largest ``version``).

Sample logs are rows, not append-only files: a batch is appended in one transaction (acknowledged
all-or-nothing), a worker replays a time range with one indexed query, monotonicity per stream is checked
against ``MAX(t_ns)`` and no torn tail needs repairing after a crash. Samples are keyed by
``(session_id, t_ns)``: timestamps strictly increase per stream, and re-sending rows already stored with
the same values is a no-op (a retried batch), while a different value at a stored timestamp is a conflict.

Threads: one connection per thread (``threading.local``), so the asyncio server may call the store from
``asyncio.to_thread`` workers and readers never wait for one another (WAL). Writers are serialised by
SQLite itself: every write transaction is ``BEGIN IMMEDIATE`` (it takes the write lock up front, so two
writers never deadlock upgrading a read lock) and waits up to ``busy_timeout`` for the lock; this also
holds across processes (workers open their own ``Store`` on the same file). Inside one process the writers
of a database file first take a process-wide gate (a ``threading.Lock`` per file): SQLite's busy handler
polls a taken lock with sleeps of 1, 2, 5, 10, 15, 20, 25, ... 100 ms, so a writer that just missed the
lock slept up to ~100 ms after it was free, while a gate's waiter wakes when the holder releases it
(``benchmarks/bench_service.py``, 4 live sessions: the slowest 1 % of the acknowledgements waited
168 ms on average for the lock before, 18-27 ms for the gate after, mostly for the holder's WAL fsync). The busy handler
still arbitrates between processes. ``synchronous=FULL``: a committed transaction survives power loss, not
just a process crash; except a frame's row, committed at ``NORMAL`` because its segment record, flushed
before, is what makes the frame durable (files.py, segment.py). Calls block, so do
not call them on the event loop thread itself.

Timestamps are ``int`` nanoseconds (DESIGN.md, "Conventions"): ``*_ns`` columns are Unix time from
``clock`` (default :func:`time.time_ns`), ``t_ns`` are sensor timestamps.
"""

from __future__ import annotations

import contextlib
import enum
import json
import os
import re
import sqlite3
import threading
import time
import uuid
import weakref
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Literal, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.messages import SensorKind


class StoreError(Exception):
    """The store cannot do what was asked; the message names the record, field or file."""


class NotFoundError(StoreError):
    """A session, frame, operation, key or snapshot does not exist (or is not visible to this owner)."""


class ConflictError(StoreError):
    """The request contradicts what is stored (a frame seq taken by other bytes, a finished operation...)."""


class FrameOrderConflict(ConflictError):
    """A new frame whose seq is below the session's latest stored seq, put with ``in_order`` (live frames
    are processed in seq order, so it could never be processed live)."""

    def __init__(self, session_id: str, seq: int, latest_seq: int) -> None:
        super().__init__(
            f"frame seq {seq} of session {session_id!r} arrives after seq {latest_seq}: live frames must "
            "arrive in increasing seq order (frames are processed in seq order); nothing was stored"
        )
        self.session_id = session_id
        self.seq = seq
        self.latest_seq = latest_seq


class _Any(enum.Enum):
    ANY = "any"


ANY_OWNER: Final = _Any.ANY
"""Owner filter that matches every owner: for workers and administration, never for a request."""

OwnerFilter = str | None | Literal[_Any.ANY]
"""An API key id (sessions of that key), ``None`` (sessions created in open mode) or :data:`ANY_OWNER`."""

SessionState = Literal["open", "closed", "failed"]
OperationState = Literal["pending", "running", "succeeded", "failed", "cancelled"]
SampleStream = Literal["imu", "odometry", "gps"]
PutStatus = Literal["created", "duplicate"]

FRAME_PARTS: Final = ("image", "right", "depth")
DONE_STATES: Final = frozenset({"succeeded", "failed", "cancelled"})
SAMPLE_COLUMNS: Final[Mapping[str, tuple[str, ...]]] = {
    "imu": ("gx", "gy", "gz", "ax", "ay", "az"),  # rad/s, m/s^2 in B (messages.ImuSample)
    "odometry": ("v", "omega"),  # m/s, rad/s (messages.OdometrySample)
    "gps": ("x", "y", "z", "sigma"),  # p_w [m], sigma [m] (messages.GpsSample)
}
_INT64_MAX: Final = 2**63 - 1
SESSION_ID_PATTERN: Final = re.compile(r"[A-Za-z0-9_-]{1,64}")  # also a directory name (files.DataDir)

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

MIGRATIONS: Final = (
    Migration(1, "initial schema", _V1),
    Migration(2, "frame parts as spans of a segment file", _V2),
)
SCHEMA_VERSION: Final = MIGRATIONS[-1].version


@dataclass(frozen=True)
class SessionRecord:
    id: str
    owner_key_id: str | None
    sensor: SensorKind
    setup: dict[str, Any]
    state: SessionState
    created_ns: int
    updated_ns: int


@dataclass(frozen=True)
class FramePart:
    path: str  # relative to the data directory (files.DataDir)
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


@dataclass(frozen=True)
class ApiKeyRecord:
    id: str
    name: str
    created_ns: int
    revoked_ns: int | None
    lookup: str = field(repr=False)  # truncated sha256 of the plaintext: an index, not the proof
    kdf: str = field(repr=False)  # e.g. "scrypt:n=16384,r=8,p=1"
    salt: bytes = field(repr=False)
    hash: bytes = field(repr=False)

    @property
    def revoked(self) -> bool:
        return self.revoked_ns is not None


@dataclass(frozen=True)
class SnapshotRecord:
    session_id: str
    upto_seq: int
    path: str  # relative to the data directory
    size: int
    sha256: str
    created_ns: int


@dataclass(frozen=True)
class Samples:
    """A time range of one sample stream: ``t_ns`` (N,) int64 and ``values`` (N, K) float64."""

    t_ns: NDArray[np.int64]
    values: NDArray[np.float64]


@dataclass(frozen=True)
class AppendResult:
    appended: int
    duplicates: int


def check_resend(stored: FrameRecord, new: FrameRecord) -> None:
    """Raise :class:`ConflictError` unless ``new`` is a re-send of ``stored`` (idempotent PUT, issue 3)."""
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


class _Conn:
    """One thread's connection and its write-transaction depth (re-entrant ``_write``)."""

    def __init__(self, conn: sqlite3.Connection) -> None:
        self.conn = conn
        self.depth = 0


def _json_dump(value: Any, what: str) -> str:
    if not isinstance(value, dict):
        raise StoreError(f"{what} must be a JSON object (dict), got {type(value).__name__}")
    try:
        return json.dumps(value, allow_nan=False, sort_keys=True, separators=(",", ":"))
    except (TypeError, ValueError) as e:
        raise StoreError(f"{what} is not JSON-serialisable: {e}") from e


def _json_load(text: str | None) -> Any:
    return None if text is None else json.loads(text)


def check_int(value: Any, what: str, lo: int = 0, hi: int = _INT64_MAX) -> int:
    """``value`` as an int in ``[lo, hi]`` (bools and floats refused), else :class:`StoreError` naming ``what``."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not lo <= int(value) <= hi:
        raise StoreError(f"{what} must be an integer in [{lo}, {hi}], got {value!r}")
    return int(value)


def _owner_clause(owner: OwnerFilter, column: str = "owner_key_id") -> tuple[str, tuple[Any, ...]]:
    if owner is ANY_OWNER:
        return "", ()
    if owner is None:
        return f" AND {column} IS NULL", ()
    return f" AND {column} = ?", (owner,)


def _owner_text(owner: OwnerFilter) -> str:
    if owner is ANY_OWNER:
        return ""
    return " for open-mode requests" if owner is None else f" for API key {owner!r}"


_GATES: Final[dict[str, threading.Lock]] = {}
_GATES_LOCK: Final = threading.Lock()


def _writer_gate(path: Path) -> threading.Lock:
    """The process-wide lock of the writers of database ``path`` (module docstring, "Threads")."""
    key = os.path.realpath(path)
    with _GATES_LOCK:
        return _GATES.setdefault(key, threading.Lock())


class Store:
    """Typed access to the service database at ``path`` (created and migrated on open)."""

    def __init__(
        self, path: str | Path, *, busy_timeout_ms: int = 10_000, clock: Callable[[], int] = time.time_ns
    ) -> None:
        self.path = Path(path)
        self.busy_timeout_ms = check_int(busy_timeout_ms, "busy_timeout_ms", 0, 2**31 - 1)
        self._clock = clock
        self._local = threading.local()
        self._all: weakref.WeakSet[_Conn] = weakref.WeakSet()
        self._lock = threading.Lock()
        self._closed = False
        if not self.path.parent.is_dir():
            raise StoreError(f"database directory {self.path.parent} does not exist")
        self._gate = _writer_gate(self.path)
        self._migrate()

    # -- connections and transactions -------------------------------------------------------------------

    def _holder(self) -> _Conn:
        if self._closed:
            raise StoreError(f"store {self.path} is closed")
        holder: _Conn | None = getattr(self._local, "conn", None)
        if holder is not None:
            return holder
        try:
            # isolation_level=None: no implicit transactions; writes use explicit BEGIN IMMEDIATE.
            conn = sqlite3.connect(
                self.path, timeout=self.busy_timeout_ms / 1000, isolation_level=None, check_same_thread=False
            )
            conn.row_factory = sqlite3.Row
            conn.execute(f"PRAGMA busy_timeout = {self.busy_timeout_ms}")
            mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if mode != "wal":
                conn.close()
                raise StoreError(f"{self.path}: SQLite refused WAL mode (journal_mode is {mode!r})")
            conn.execute("PRAGMA synchronous = FULL")
            conn.execute("PRAGMA foreign_keys = ON")
        except sqlite3.Error as e:
            raise StoreError(f"cannot open database {self.path}: {e}") from e
        holder = _Conn(conn)
        # The connection closes when its thread ends (thread-local storage is dropped) or on close().
        weakref.finalize(holder, conn.close)
        with self._lock:
            self._all.add(holder)
        self._local.conn = holder
        return holder

    def close(self) -> None:
        """Close every thread's connection; later calls raise :class:`StoreError`."""
        with self._lock:
            self._closed = True
            holders = list(self._all)
        for h in holders:
            h.conn.close()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextmanager
    def write(self) -> Iterator[sqlite3.Connection]:
        """A write transaction (``BEGIN IMMEDIATE``: holds the database write lock until it ends).

        Re-entrant on one thread: a nested ``write()`` joins the outer transaction. Files published
        inside it (files.FrameStore) are therefore ordered with respect to every other writer.
        """
        h = self._holder()
        if h.depth:
            h.depth += 1
            try:
                yield h.conn
            finally:
                h.depth -= 1
            return
        with self._gate:
            try:
                h.conn.execute("BEGIN IMMEDIATE")
            except sqlite3.Error as e:
                raise StoreError(f"{self.path}: cannot start a write transaction: {e}") from e
            h.depth = 1
            try:
                yield h.conn
                h.conn.execute("COMMIT")
            except BaseException as e:
                if h.conn.in_transaction:
                    h.conn.execute("ROLLBACK")
                if isinstance(e, sqlite3.Error):
                    raise StoreError(f"{self.path}: write failed: {e}") from e
                raise
            finally:
                h.depth = 0

    def _rows(self, sql: str, params: Sequence[Any] = ()) -> list[sqlite3.Row]:
        try:
            return self._holder().conn.execute(sql, params).fetchall()
        except sqlite3.Error as e:
            raise StoreError(f"{self.path}: query failed: {e}") from e

    def _row(self, sql: str, params: Sequence[Any] = ()) -> sqlite3.Row | None:
        rows = self._rows(sql, params)
        return rows[0] if rows else None

    def journal_mode(self) -> str:
        return str(self._rows("PRAGMA journal_mode")[0][0])

    # -- schema ------------------------------------------------------------------------------------------

    def schema_version(self) -> int:
        """The largest applied migration (0 for an empty database)."""
        if (
            self._row("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'schema_migrations'")
            is None
        ):
            return 0
        row = self._row("SELECT MAX(version) FROM schema_migrations")
        return int(row[0]) if row is not None and row[0] is not None else 0

    def _migrate(self) -> None:
        """Apply pending migrations; a database at the current version is not written at all."""
        if self._check_version() == SCHEMA_VERSION:
            return
        with self.write() as conn:
            current = self._check_version()  # another process may have migrated meanwhile
            conn.execute(
                "CREATE TABLE IF NOT EXISTS schema_migrations (version INTEGER PRIMARY KEY, "
                "description TEXT NOT NULL, applied_ns INTEGER NOT NULL) STRICT"
            )
            for m in MIGRATIONS:
                if m.version > current:
                    for statement in m.statements:
                        conn.execute(statement)
                    conn.execute(
                        "INSERT INTO schema_migrations VALUES (?, ?, ?)",
                        (m.version, m.description, self._clock()),
                    )

    def _check_version(self) -> int:
        version = self.schema_version()
        if version > SCHEMA_VERSION:
            raise StoreError(
                f"{self.path} is at schema version {version}, newer than this slam-service supports "
                f"({SCHEMA_VERSION}): upgrade slam-service or use a database of this version"
            )
        if version == 0:
            tables = [r[0] for r in self._rows("SELECT name FROM sqlite_master WHERE type = 'table'")]
            if tables:
                raise StoreError(
                    f"{self.path} is not a slam-service database (no schema_migrations table; "
                    f"tables: {', '.join(sorted(tables))})"
                )
        return version

    # -- sessions ----------------------------------------------------------------------------------------

    @staticmethod
    def _session(row: sqlite3.Row) -> SessionRecord:
        return SessionRecord(
            row["id"],
            row["owner_key_id"],
            row["sensor"],
            json.loads(row["setup_json"]),
            row["state"],
            row["created_ns"],
            row["updated_ns"],
        )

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
        setup_json = _json_dump(setup, "session setup")
        now = self._clock()
        with self.write() as conn:
            if conn.execute("SELECT 1 FROM sessions WHERE id = ?", (sid,)).fetchone() is not None:
                raise ConflictError(f"session {sid!r} already exists")
            conn.execute(
                "INSERT INTO sessions VALUES (?, ?, ?, ?, 'open', ?, ?)",
                (sid, owner_key_id, sensor, setup_json, now, now),
            )
        return SessionRecord(sid, owner_key_id, sensor, json.loads(setup_json), "open", now, now)

    def get_session(self, session_id: str, *, owner: OwnerFilter) -> SessionRecord:
        clause, params = _owner_clause(owner)
        row = self._row(f"SELECT * FROM sessions WHERE id = ?{clause}", (session_id, *params))
        if row is None:
            raise NotFoundError(f"session {session_id!r} not found{_owner_text(owner)}")
        return self._session(row)

    def list_sessions(
        self, *, owner: OwnerFilter, state: SessionState | None = None, limit: int | None = None
    ) -> list[SessionRecord]:
        """Sessions of ``owner``, oldest first."""
        clause, params = _owner_clause(owner)
        if state is not None:
            clause += " AND state = ?"
            params = (*params, state)
        lim = "" if limit is None else f" LIMIT {check_int(limit, 'limit')}"
        rows = self._rows(f"SELECT * FROM sessions WHERE 1{clause} ORDER BY created_ns, id{lim}", params)
        return [self._session(r) for r in rows]

    def session_ids(self) -> set[str]:
        return {r[0] for r in self._rows("SELECT id FROM sessions")}

    def set_session_state(self, session_id: str, state: SessionState, *, owner: OwnerFilter) -> SessionRecord:
        if state not in get_args(SessionState):
            raise StoreError(
                f"session state must be one of {', '.join(get_args(SessionState))}, got {state!r}"
            )
        clause, params = _owner_clause(owner)
        with self.write() as conn:
            cur = conn.execute(
                f"UPDATE sessions SET state = ?, updated_ns = ? WHERE id = ?{clause}",
                (state, self._clock(), session_id, *params),
            )
            if cur.rowcount == 0:
                raise NotFoundError(f"session {session_id!r} not found{_owner_text(owner)}")
        return self.get_session(session_id, owner=owner)

    def delete_session(self, session_id: str, *, owner: OwnerFilter) -> SessionRecord:
        """Delete the session's rows (frames, samples, snapshots cascade); files.FrameStore removes files."""
        with self.write():
            record = self.get_session(session_id, owner=owner)
            self._holder().conn.execute("DELETE FROM sessions WHERE id = ?", (session_id,))
        return record

    def _require_session(self, conn: sqlite3.Connection, session_id: str) -> str:
        """The session's state, or :class:`NotFoundError`."""
        row = conn.execute("SELECT state FROM sessions WHERE id = ?", (session_id,)).fetchone()
        if row is None:
            raise NotFoundError(f"session {session_id!r} not found")
        return str(row[0])

    def _require_open(self, conn: sqlite3.Connection, session_id: str, what: str) -> None:
        state = self._require_session(conn, session_id)
        if state != "open":
            raise ConflictError(f"session {session_id!r} is {state}: it accepts no more {what}")

    # -- frames ------------------------------------------------------------------------------------------

    @staticmethod
    def _frame(row: sqlite3.Row) -> FrameRecord:
        parts = {
            p: FramePart(row[f"{p}_path"], row[f"{p}_bytes"], row[f"{p}_offset"])
            for p in FRAME_PARTS
            if row[f"{p}_path"] is not None
        }
        return FrameRecord(
            row["session_id"], row["seq"], row["t_ns"], row["sha256"], parts, row["committed_ns"]
        )

    def find_frame(self, session_id: str, seq: int) -> FrameRecord | None:
        row = self._row("SELECT * FROM frames WHERE session_id = ? AND seq = ?", (session_id, seq))
        return None if row is None else self._frame(row)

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
        (checked by the insert itself, so concurrent puts of one session commit in increasing seq order).
        The insert is one statement in autocommit mode: SQLite takes the
        write lock, inserts and commits (WAL fsync) inside one call that releases the GIL, so the lock is
        never held while this thread waits for the GIL. ``timings`` receives ``lock`` (waiting for the
        gate) and ``commit`` (the statement) [s]. ``sync=False`` commits without the WAL fsync
        (``synchronous=NORMAL`` for this statement: the row survives a process crash, not a power loss),
        for a frame whose segment record is already durable and re-indexed by recovery (segment.py).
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
        names = ", ".join(f"{p}_path, {p}_bytes, {p}_offset" for p in FRAME_PARTS)
        sql = (
            f"INSERT INTO frames (session_id, seq, t_ns, sha256, {names}, committed_ns) "
            f"SELECT ?, ?, ?, ?, {', '.join('?' * 3 * len(FRAME_PARTS))}, ? "
            "WHERE EXISTS (SELECT 1 FROM sessions WHERE id = ? AND state = 'open') "
            f"AND NOT EXISTS (SELECT 1 FROM frames WHERE session_id = ? AND {taken})"
        )
        sid = frame.session_id
        h = self._holder()
        t0 = time.perf_counter()
        with self._gate if h.depth == 0 else contextlib.nullcontext():
            t1 = time.perf_counter()
            now = frame.committed_ns or self._clock()
            try:
                if not sync:
                    h.conn.execute("PRAGMA synchronous = NORMAL")
                try:
                    cur = h.conn.execute(
                        sql, (sid, frame.seq, frame.t_ns, frame.sha256, *values, now, sid, sid, frame.seq)
                    )
                finally:
                    if not sync:
                        h.conn.execute("PRAGMA synchronous = FULL")
            except sqlite3.Error as e:
                raise StoreError(
                    f"{self.path}: cannot insert frame seq {frame.seq} of session {sid!r}: {e}"
                ) from e
        if timings is not None:
            timings["lock"] = t1 - t0
            timings["commit"] = time.perf_counter() - t1
        if cur.rowcount == 1:
            return "created", FrameRecord(sid, frame.seq, frame.t_ns, frame.sha256, frame.parts, now)
        # Nothing inserted: say why (committed state, read after the fact).
        stored = self.find_frame(sid, frame.seq)
        if stored is not None:
            check_resend(stored, frame)
            return "duplicate", stored
        state = self._require_session(h.conn, sid)
        if state != "open":
            raise ConflictError(f"session {sid!r} is {state}: it accepts no more frames")
        latest = self.last_frame_seq(sid)
        if in_order and latest is not None and frame.seq < latest:
            raise FrameOrderConflict(sid, frame.seq, latest)
        raise StoreError(
            f"frame seq {frame.seq} of session {sid!r} was not stored (a concurrent change); retry"
        )

    def list_frames(
        self, session_id: str, *, after_seq: int = -1, limit: int | None = None
    ) -> list[FrameRecord]:
        """Frames with ``seq > after_seq`` in seq order (a worker's replay after a snapshot)."""
        lim = "" if limit is None else f" LIMIT {check_int(limit, 'limit')}"
        rows = self._rows(
            f"SELECT * FROM frames WHERE session_id = ? AND seq > ? ORDER BY seq{lim}",
            (session_id, after_seq),
        )
        return [self._frame(r) for r in rows]

    def frame_count(self, session_id: str) -> int:
        return int(self._rows("SELECT COUNT(*) FROM frames WHERE session_id = ?", (session_id,))[0][0])

    def last_frame_seq(self, session_id: str) -> int | None:
        return self._rows("SELECT MAX(seq) FROM frames WHERE session_id = ?", (session_id,))[0][0]

    # -- sample logs (IMU, odometry, GPS) --------------------------------------------------------------

    def append_samples(
        self, session_id: str, stream: SampleStream, t_ns: ArrayLike, values: ArrayLike
    ) -> AppendResult:
        """Append a batch of one stream atomically; see the module docstring for the rules."""
        if stream not in SAMPLE_COLUMNS:
            raise StoreError(f"sample stream must be one of {', '.join(SAMPLE_COLUMNS)}, got {stream!r}")
        cols = SAMPLE_COLUMNS[stream]
        t = np.asarray(t_ns)
        v = np.asarray(values, dtype=np.float64)
        if t.ndim != 1 or not (np.issubdtype(t.dtype, np.integer) or t.size == 0):
            raise StoreError(
                f"{stream} t_ns must be a 1-D integer array, got shape {t.shape} dtype {t.dtype}"
            )
        t = t.astype(np.int64)
        if t.size == 0 and v.size == 0:
            v = v.reshape(0, len(cols))
        if v.shape != (t.size, len(cols)):
            raise StoreError(
                f"{stream} values must have shape ({t.size}, {len(cols)}) ({', '.join(cols)}), got {v.shape}"
            )
        bad = np.flatnonzero(~np.isfinite(v).all(axis=1))
        if bad.size:
            c = cols[int(np.flatnonzero(~np.isfinite(v[bad[0]]))[0])]
            raise StoreError(f"{stream} sample {int(bad[0])} ({c}) is not finite: {v[bad[0]].tolist()}")
        if t.size and int(t.min()) < 0:
            raise StoreError(f"{stream} t_ns must be >= 0, got {int(t.min())} at sample {int(np.argmin(t))}")
        back = np.flatnonzero(np.diff(t) <= 0)
        if back.size:
            i = int(back[0]) + 1
            raise StoreError(f"{stream} t_ns must increase strictly: sample {i} has {t[i]} after {t[i - 1]}")
        table = f"{stream}_samples"
        with self.write() as conn:
            self._require_open(conn, session_id, f"{stream} samples")
            if t.size == 0:
                return AppendResult(0, 0)
            last = conn.execute(
                f"SELECT MAX(t_ns) FROM {table} WHERE session_id = ?", (session_id,)
            ).fetchone()[0]
            n_old = 0 if last is None else int(np.searchsorted(t, last, side="right"))
            if n_old:
                stored = {
                    r[0]: tuple(r[1:])
                    for r in conn.execute(
                        f"SELECT t_ns, {', '.join(cols)} FROM {table} WHERE session_id = ? AND t_ns BETWEEN ? AND ?",
                        (session_id, int(t[0]), int(t[n_old - 1])),
                    )
                }
                for i in range(n_old):
                    row = stored.get(int(t[i]))
                    if row != tuple(v[i].tolist()):
                        raise ConflictError(
                            f"{stream} sample {i} of session {session_id!r} at t_ns {int(t[i])} is not after the "
                            f"last stored sample ({last})"
                            + ("" if row is None else f" and differs from the stored one {list(row)}")
                        )
            conn.executemany(
                f"INSERT INTO {table} VALUES (?, ?, {', '.join('?' * len(cols))})",
                (
                    (session_id, int(ti), *vi)
                    for ti, vi in zip(t[n_old:].tolist(), v[n_old:].tolist(), strict=True)
                ),
            )
        return AppendResult(t.size - n_old, n_old)

    def read_samples(
        self, session_id: str, stream: SampleStream, *, start_ns: int | None = None, end_ns: int | None = None
    ) -> Samples:
        """Samples with ``start_ns <= t_ns <= end_ns`` (either bound optional) in time order."""
        if stream not in SAMPLE_COLUMNS:
            raise StoreError(f"sample stream must be one of {', '.join(SAMPLE_COLUMNS)}, got {stream!r}")
        cols = SAMPLE_COLUMNS[stream]
        lo = -1 if start_ns is None else check_int(start_ns, "start_ns", -1)
        hi = _INT64_MAX if end_ns is None else check_int(end_ns, "end_ns", -1)
        rows = self._rows(
            f"SELECT t_ns, {', '.join(cols)} FROM {stream}_samples WHERE session_id = ? AND t_ns BETWEEN ? AND ? "
            "ORDER BY t_ns",
            (session_id, lo, hi),
        )
        t = np.array([r[0] for r in rows], dtype=np.int64)
        v = np.array([tuple(r[1:]) for r in rows], dtype=np.float64).reshape(len(rows), len(cols))
        return Samples(t, v)

    def last_sample_ns(self, session_id: str, stream: SampleStream) -> int | None:
        if stream not in SAMPLE_COLUMNS:
            raise StoreError(f"sample stream must be one of {', '.join(SAMPLE_COLUMNS)}, got {stream!r}")
        return self._rows(f"SELECT MAX(t_ns) FROM {stream}_samples WHERE session_id = ?", (session_id,))[0][0]

    # -- snapshots ---------------------------------------------------------------------------------------

    @staticmethod
    def _snapshot(row: sqlite3.Row) -> SnapshotRecord:
        return SnapshotRecord(
            *(row[k] for k in ("session_id", "upto_seq", "path", "size", "sha256", "created_ns"))
        )

    def commit_snapshot(
        self, session_id: str, upto_seq: int, path: str, size: int, sha256: str, publish: Callable[[], None]
    ) -> tuple[SnapshotRecord, SnapshotRecord | None]:
        """Record a snapshot (replacing one at the same ``upto_seq``); returns (new, replaced or None).

        ``publish()`` moves the fsynced file into place inside the transaction, as for frames. The caller
        deletes the replaced snapshot's file.
        """
        check_int(upto_seq, "snapshot upto_seq", -1)
        with self.write() as conn:
            self._require_session(conn, session_id)
            old = conn.execute(
                "SELECT * FROM snapshots WHERE session_id = ? AND upto_seq = ?", (session_id, upto_seq)
            ).fetchone()
            publish()
            now = self._clock()
            conn.execute(
                "INSERT OR REPLACE INTO snapshots VALUES (?, ?, ?, ?, ?, ?)",
                (session_id, upto_seq, path, size, sha256, now),
            )
        return SnapshotRecord(session_id, upto_seq, path, size, sha256, now), (
            None if old is None else self._snapshot(old)
        )

    def latest_snapshot(self, session_id: str) -> SnapshotRecord | None:
        row = self._row(
            "SELECT * FROM snapshots WHERE session_id = ? ORDER BY upto_seq DESC LIMIT 1", (session_id,)
        )
        return None if row is None else self._snapshot(row)

    def list_snapshots(self, session_id: str) -> list[SnapshotRecord]:
        rows = self._rows("SELECT * FROM snapshots WHERE session_id = ? ORDER BY upto_seq", (session_id,))
        return [self._snapshot(r) for r in rows]

    def delete_snapshot(self, session_id: str, upto_seq: int) -> SnapshotRecord:
        with self.write() as conn:
            row = conn.execute(
                "SELECT * FROM snapshots WHERE session_id = ? AND upto_seq = ?", (session_id, upto_seq)
            ).fetchone()
            if row is None:
                raise NotFoundError(f"snapshot upto_seq {upto_seq} of session {session_id!r} not found")
            conn.execute(
                "DELETE FROM snapshots WHERE session_id = ? AND upto_seq = ?", (session_id, upto_seq)
            )
        return self._snapshot(row)

    # -- operations and idempotency keys ---------------------------------------------------------------

    @staticmethod
    def _operation(row: sqlite3.Row) -> OperationRecord:
        return OperationRecord(
            row["id"],
            row["kind"],
            row["owner_key_id"],
            row["session_id"],
            row["state"],
            json.loads(row["metadata_json"]),
            _json_load(row["response_json"]),
            _json_load(row["error_json"]),
            bool(row["cancel_requested"]),
            row["created_ns"],
            row["updated_ns"],
        )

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
        metadata_json = _json_dump(metadata, "operation metadata")
        if (idempotency_key is None) != (request_sha256 is None):
            raise StoreError("idempotency_key and request_sha256 go together")
        if idempotency_key is not None and not 1 <= len(idempotency_key) <= 255:
            raise StoreError(f"idempotency key must be 1 to 255 characters, got {len(idempotency_key)}")
        now = self._clock()
        op_id = uuid.uuid4().hex
        with self.write() as conn:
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
                self._require_session(conn, session_id)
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
        clause, params = _owner_clause(owner)
        row = self._row(f"SELECT * FROM operations WHERE id = ?{clause}", (op_id, *params))
        if row is None:
            raise NotFoundError(f"operation {op_id!r} not found{_owner_text(owner)}")
        return self._operation(row)

    def list_operations(
        self, *, owner: OwnerFilter, states: Sequence[OperationState] | None = None
    ) -> list[OperationRecord]:
        """Operations of ``owner`` (optionally only in ``states``), oldest first; on restart the service
        resumes ``list_operations(owner=ANY_OWNER, states=("pending", "running"))``."""
        clause, params = _owner_clause(owner)
        if states is not None:
            clause += f" AND state IN ({', '.join('?' * len(states))})"
            params = (*params, *states)
        rows = self._rows(f"SELECT * FROM operations WHERE 1{clause} ORDER BY created_ns, id", params)
        return [self._operation(r) for r in rows]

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
        params: list[Any] = [self._clock()]
        for column, value in (
            ("state", state),
            ("metadata_json", None if metadata is None else _json_dump(metadata, "operation metadata")),
            ("session_id", session_id),
        ):
            if value is not None:
                sets.append(f"{column} = ?")
                params.append(value)
        with self.write() as conn:
            self._require_unfinished(op_id)
            if session_id is not None:
                self._require_session(conn, session_id)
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
        response_json = None if response is None else _json_dump(response, "operation response")
        error_json = None if error is None else _json_dump(error, "operation error")
        with self.write() as conn:
            self._require_unfinished(op_id)
            conn.execute(
                "UPDATE operations SET state = ?, response_json = ?, error_json = ?, updated_ns = ? WHERE id = ?",
                (state, response_json, error_json, self._clock(), op_id),
            )
        return self.get_operation(op_id, owner=ANY_OWNER)

    def _require_unfinished(self, op_id: str) -> OperationRecord:
        op = self.get_operation(op_id, owner=ANY_OWNER)
        if op.done:
            raise ConflictError(f"operation {op_id!r} is already done ({op.state})")
        return op

    def request_cancel(self, op_id: str, *, owner: OwnerFilter) -> OperationRecord:
        """Set ``cancel_requested`` (the runner polls it); cancelling a finished operation changes nothing."""
        with self.write() as conn:
            op = self.get_operation(op_id, owner=owner)
            if not op.done:
                conn.execute(
                    "UPDATE operations SET cancel_requested = 1, updated_ns = ? WHERE id = ?",
                    (self._clock(), op_id),
                )
        return self.get_operation(op_id, owner=owner)

    def prune_idempotency_keys(self, older_than_ns: int) -> int:
        """Forget idempotency keys created before ``older_than_ns``; returns how many."""
        with self.write() as conn:
            return conn.execute(
                "DELETE FROM idempotency_keys WHERE created_ns < ?", (older_than_ns,)
            ).rowcount

    # -- API keys (hashing lives in keys.py) -----------------------------------------------------------

    @staticmethod
    def _api_key(row: sqlite3.Row) -> ApiKeyRecord:
        return ApiKeyRecord(
            row["id"],
            row["name"],
            row["created_ns"],
            row["revoked_ns"],
            row["lookup"],
            row["kdf"],
            row["salt"],
            row["hash"],
        )

    def insert_api_key(
        self, key_id: str, name: str, *, lookup: str, kdf: str, salt: bytes, hash: bytes
    ) -> ApiKeyRecord:
        now = self._clock()
        with self.write() as conn:
            if conn.execute("SELECT 1 FROM api_keys WHERE id = ?", (key_id,)).fetchone() is not None:
                raise ConflictError(f"API key {key_id!r} already exists")
            conn.execute(
                "INSERT INTO api_keys VALUES (?, ?, ?, ?, ?, ?, ?, NULL)",
                (key_id, name, lookup, kdf, salt, hash, now),
            )
        return ApiKeyRecord(key_id, name, now, None, lookup, kdf, salt, hash)

    def get_api_key(self, key_id: str) -> ApiKeyRecord:
        row = self._row("SELECT * FROM api_keys WHERE id = ?", (key_id,))
        if row is None:
            raise NotFoundError(f"API key {key_id!r} not found")
        return self._api_key(row)

    def api_keys_by_lookup(self, lookup: str) -> list[ApiKeyRecord]:
        return [self._api_key(r) for r in self._rows("SELECT * FROM api_keys WHERE lookup = ?", (lookup,))]

    def list_api_keys(self, *, include_revoked: bool = True) -> list[ApiKeyRecord]:
        where = "" if include_revoked else " WHERE revoked_ns IS NULL"
        return [
            self._api_key(r) for r in self._rows(f"SELECT * FROM api_keys{where} ORDER BY created_ns, id")
        ]

    def api_key_count(self) -> int:
        """Keys ever created, revoked ones included (open mode ends with the first key, keys.py)."""
        return int(self._rows("SELECT COUNT(*) FROM api_keys")[0][0])

    def revoke_api_key(self, key_id: str) -> ApiKeyRecord:
        """Revoke a key (revoking it again keeps the first revocation time)."""
        with self.write() as conn:
            self.get_api_key(key_id)
            conn.execute(
                "UPDATE api_keys SET revoked_ns = ? WHERE id = ? AND revoked_ns IS NULL",
                (self._clock(), key_id),
            )
        return self.get_api_key(key_id)
