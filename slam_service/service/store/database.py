"""The connection policy of the service database: SQLite in WAL mode, one connection per thread, one
writer at a time (DESIGN.md, "Process model"). Every aggregate of the store runs its SQL through it.

Threads: one connection per thread (``threading.local``), so the asyncio server may call the store from
``asyncio.to_thread`` workers and readers never wait for one another (WAL). Every write transaction is
``BEGIN IMMEDIATE``: it takes the write lock up front, so two writers never deadlock upgrading a read
lock, and waits up to ``busy_timeout`` for it; this also holds across processes (workers open their own
store on the same file). Inside one process the writers of a database file first take a process-wide
gate (a ``threading.Lock`` per file): SQLite's busy handler polls a taken lock with growing sleeps, so a
writer that just missed the lock would sleep on after it was free, while a gate's waiter wakes when the
holder releases it. The busy handler still arbitrates between processes.

Durability: ``synchronous=FULL``, so a committed transaction survives power loss, not just a process
crash; a statement may ask for ``NORMAL`` when what it records is durable elsewhere already (a frame's
row, whose segment record was flushed first: files.py, segment.py). Calls block: do not make them on the
event loop thread itself.

Disk space: the file is in incremental auto-vacuum mode (``auto_vacuum = INCREMENTAL``), so the pages a
deletion frees can be given back to the file system: :meth:`Database.reclaim` (run after a session is
deleted, and on open) hands the free pages back in steps of :data:`RECLAIM_STEP_PAGES`, each its own short
write under the gate so that other writers interleave, then checkpoints the WAL so that ``slam.db`` itself
shrinks. The mode can only be chosen before the first table exists or by a ``VACUUM``: a database made
without it is converted once on open (:func:`.schema.migrate`). The WAL file is cut back to
:data:`WAL_SIZE_LIMIT` bytes when it restarts (``journal_size_limit``), so a large deletion does not leave
it at its peak size either.
"""

from __future__ import annotations

import contextlib
import os
import sqlite3
import threading
import time
import weakref
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Final

from slam_service.service.store import schema
from slam_service.service.store.errors import StoreError, check_int

RECLAIM_STEP_PAGES: Final = 1024
"""Free pages handed back per write in :meth:`Database.reclaim` (4 MiB at SQLite's default page size)."""
WAL_SIZE_LIMIT: Final = 64 * 1024 * 1024
"""Bytes the WAL file keeps when it restarts after a checkpoint (``PRAGMA journal_size_limit``)."""


class _Conn:
    """One thread's connection and its write-transaction depth (re-entrant ``write``)."""

    def __init__(self, conn: sqlite3.Connection) -> None:
        self.conn = conn
        self.depth = 0


_GATES: Final[dict[str, threading.Lock]] = {}
_GATES_LOCK: Final = threading.Lock()


def _writer_gate(path: Path) -> threading.Lock:
    """The process-wide lock of the writers of database ``path`` (module docstring, "Threads")."""
    key = os.path.realpath(path)
    with _GATES_LOCK:
        return _GATES.setdefault(key, threading.Lock())


class Database:
    """The database file at ``path``, created and migrated (:mod:`.schema`) on open. ``clock`` gives the
    ``*_ns`` timestamps the aggregates write (:meth:`now`)."""

    def __init__(
        self, path: str | Path, *, busy_timeout_ms: int = 10_000, clock: Callable[[], int] = time.time_ns
    ) -> None:
        self.path = Path(path)
        self.busy_timeout_ms = check_int(busy_timeout_ms, "busy_timeout_ms", 0, 2**31 - 1)
        self.now = clock
        self._local = threading.local()
        self._all: weakref.WeakSet[_Conn] = weakref.WeakSet()
        self._lock = threading.Lock()
        self._closed = False
        if not self.path.parent.is_dir():
            raise StoreError(f"database directory {self.path.parent} does not exist")
        self._gate = _writer_gate(self.path)
        schema.migrate(self)
        self.reclaim()  # pages a deletion inside a transaction, or a crash mid-reclaim, left free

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
            conn.execute(f"PRAGMA journal_size_limit = {WAL_SIZE_LIMIT}")
        except sqlite3.Error as e:
            raise StoreError(f"cannot open database {self.path}: {e}") from e
        holder = _Conn(conn)
        # The connection closes when its thread ends (thread-local storage is dropped) or on close().
        weakref.finalize(holder, conn.close)
        with self._lock:
            self._all.add(holder)
        self._local.conn = holder
        return holder

    def connection(self) -> sqlite3.Connection:
        """This thread's connection (opened on first use)."""
        return self._holder().conn

    def close(self) -> None:
        """Close every thread's connection; later calls raise :class:`StoreError`."""
        with self._lock:
            self._closed = True
            holders = list(self._all)
        for h in holders:
            h.conn.close()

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

    @contextmanager
    def autocommit(
        self, *, sync: bool = True, timings: dict[str, float] | None = None
    ) -> Iterator[sqlite3.Connection]:
        """This thread's connection for one write statement in autocommit mode, under the writer gate
        (joined, inside a :meth:`write`). SQLite takes the write lock, writes and commits (WAL fsync)
        inside that one call, which releases the GIL, so the lock is never held while this thread waits
        for the GIL. ``sync=False`` runs the statement at ``synchronous=NORMAL`` (no fsync: it survives a
        process crash, not a power loss). ``timings`` receives ``lock`` (waiting for the gate) and
        ``commit`` (the statement) [s]. sqlite3 errors propagate: the caller names the statement."""
        h = self._holder()
        t0 = time.perf_counter()
        with self._gate if h.depth == 0 else contextlib.nullcontext():
            t1 = time.perf_counter()
            if not sync:
                h.conn.execute("PRAGMA synchronous = NORMAL")
            try:
                yield h.conn
            finally:
                if not sync:
                    h.conn.execute("PRAGMA synchronous = FULL")
        if timings is not None:
            timings["lock"] = t1 - t0
            timings["commit"] = time.perf_counter() - t1

    def auto_vacuum(self) -> int:
        """The file's auto-vacuum mode: 0 none, 1 full, 2 incremental."""
        return int(self.rows("PRAGMA auto_vacuum")[0][0])

    def free_pages(self) -> int:
        """Pages of the file that hold no data (``PRAGMA freelist_count``)."""
        return int(self.rows("PRAGMA freelist_count")[0][0])

    def reclaim(self) -> int:
        """Give the free pages back to the file system (module docstring, "Disk space"); returns how many.

        Inside a write transaction of this thread it does nothing (the pages are reclaimed by the next
        call outside one): ``incremental_vacuum`` would run in that transaction and hold the write lock
        for as long as it takes."""
        if self._holder().depth or self.auto_vacuum() != 2:
            return 0
        freed = 0
        while (free := self.free_pages()) > 0:
            with self.autocommit() as conn:
                try:
                    # executescript steps the pragma to its end: execute() would free a single page
                    conn.executescript(f"PRAGMA incremental_vacuum({RECLAIM_STEP_PAGES});")
                except sqlite3.Error as e:
                    raise StoreError(f"{self.path}: incremental vacuum failed: {e}") from e
            left = self.free_pages()
            if left >= free:  # nothing moved (cannot happen in incremental mode): do not spin
                break
            freed += free - left
        if freed:
            # A passive checkpoint waits for no reader; the file shrinks once the WAL is copied back
            # (if a reader holds an old snapshot, a later automatic checkpoint does it).
            self.rows("PRAGMA wal_checkpoint(PASSIVE)")
        return freed

    def rows(self, sql: str, params: Sequence[Any] = ()) -> list[sqlite3.Row]:
        """A read on this thread's connection; an SQLite error becomes a :class:`StoreError`."""
        try:
            return self._holder().conn.execute(sql, params).fetchall()
        except sqlite3.Error as e:
            raise StoreError(f"{self.path}: query failed: {e}") from e

    def row(self, sql: str, params: Sequence[Any] = ()) -> sqlite3.Row | None:
        rows = self.rows(sql, params)
        return rows[0] if rows else None

    def journal_mode(self) -> str:
        return str(self.rows("PRAGMA journal_mode")[0][0])

    def schema_version(self) -> int:
        return schema.schema_version(self)


class Aggregate:
    """The SQL of one kind of record (sessions, frames...) over a database: what an aggregate holds."""

    def __init__(self, db: Database) -> None:
        self.db = db
