"""Durable frame and snapshot files under the data directory (:mod:`.data_dir`), indexed by the store
(DESIGN.md, "Process model").

Durability rule: a frame is acknowledged only after its bytes are fsynced and its row is committed.
``put_frame`` appends the frame as one record to its session's segment and flushes it (one
``fdatasync``), then inserts the row (one autocommit statement) without a WAL fsync of its own: the
record holds everything the row does, and start-up recovery (:meth:`FrameStore.recover`) indexes a
record whose row a power loss took. So an acknowledgement waits for one disk flush, not four (segment.py
says why that count matters). Puts of one session are serialised (the segment's writer lock, held from
the duplicate check to the row), so its records are in commit order; a put that fails after its append
voids its record. A crash leaves at worst a torn last record, which recovery cuts off. Version-1 data
directories (one file per part, offset 0) are still read.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import secrets
import shutil
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final, get_args

from slam_service.messages import Frame, ImageRef, SensorKind
from slam_service.service import segment
from slam_service.service.data_dir import SEGMENT_NAME, DataDir
from slam_service.service.durable import (
    ensure_dir,
    fsync_dir,
    is_temporary,
    stage_file,
    unlink_quietly,
)
from slam_service.service.store import (
    ANY_OWNER,
    ConflictError,
    FrameOrderConflict,
    FramePart,
    FrameRecord,
    FrameTimeConflict,
    OwnerFilter,
    PutStatus,
    SessionRecord,
    SnapshotRecord,
    Store,
    StoreError,
    check_int,
    check_resend,
)

_SEQ_DIGITS: Final = 10

# The parts a frame of each sensor carries: `image`, plus `right` or `depth` by sensor.
SENSOR_PARTS: Final[Mapping[str, frozenset[str]]] = {
    "mono": frozenset({"image"}),
    "mono-inertial": frozenset({"image"}),
    "stereo": frozenset({"image", "right"}),
    "stereo-inertial": frozenset({"image", "right"}),
    "rgbd": frozenset({"image", "depth"}),
    "rgbd-inertial": frozenset({"image", "depth"}),
}
assert set(SENSOR_PARTS) == set(get_args(SensorKind))


def content_sha256(parts: Mapping[str, bytes]) -> str:
    """The frame's content digest: sha256 over ``name NUL len(8 bytes, big endian) bytes`` of each part,
    parts in name order (unambiguous framing: no two different part sets hash the same input)."""
    h = hashlib.sha256()
    for name in sorted(parts):
        data = parts[name]
        h.update(name.encode("ascii") + b"\0" + len(data).to_bytes(8, "big"))
        h.update(data)
    return h.hexdigest()


@dataclass(frozen=True)
class PutResult:
    status: PutStatus  # "created" or "duplicate" (conflicts raise store.ConflictError)
    record: FrameRecord
    # Where put_frame's time went [s]: prepare (session row, digest, re-send check), write (parts written
    # and fsynced), lock (waiting for the database
    # write lock), publish (renames + directory fsync), commit (row insert + WAL fsync); cpu and runqueue
    # are the calling thread's CPU time and its wait for a CPU over the whole call (see ThreadClock).
    timings_s: Mapping[str, float] = field(default_factory=dict)


def _run_delay_ns() -> int | None:
    """The calling thread's run-queue wait so far [ns] (Linux ``/proc/thread-self/schedstat``), else None."""
    try:
        with open("/proc/thread-self/schedstat", "rb") as f:
            return int(f.read().split()[1])
    except (OSError, IndexError, ValueError):
        return None


class ThreadClock:
    """Wall time, CPU time and run-queue wait of the calling thread since creation: wall minus both is
    time blocked (disk, locks, the GIL)."""

    def __init__(self) -> None:
        self.wall0 = time.perf_counter()
        self.cpu0 = time.thread_time()
        self.runq0 = _run_delay_ns()

    def totals(self) -> dict[str, float]:
        out = {"cpu": time.thread_time() - self.cpu0}
        runq = _run_delay_ns()
        if runq is not None and self.runq0 is not None:
            out["runqueue"] = (runq - self.runq0) / 1e9
        return out


@dataclass(frozen=True)
class FrameData:
    record: FrameRecord
    parts: dict[str, bytes]


@dataclass
class RecoveryReport:
    """What :meth:`FrameStore.recover` removed, and rows whose files are missing (data loss: should be empty)."""

    removed_temporary: list[str] = field(default_factory=list)
    removed_orphans: list[str] = field(default_factory=list)
    removed_session_dirs: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    # Frames whose segment record was durable but whose row was not (a power loss after the acknowledgement,
    # or a crash between flush and commit), indexed again: "<segment>: seq N".
    reindexed: list[str] = field(default_factory=list)
    truncated: list[str] = field(
        default_factory=list
    )  # torn segment tails cut off: "<segment>: N bytes at M"
    unreadable: list[str] = field(default_factory=list)  # records whose bytes do not match their digest


class FrameStore:
    """Frame and snapshot files under a :class:`DataDir`, indexed by a :class:`~.store.Store`."""

    def __init__(self, store: Store, data_dir: DataDir) -> None:
        self.store = store
        self.data_dir = data_dir

    @classmethod
    def open(cls, root: str | Path) -> FrameStore:
        """The data directory ``root`` (created if missing) with its database."""
        data_dir = DataDir(root)
        ensure_dir(data_dir.root)
        return cls(Store(data_dir.db_path), data_dir)

    def close(self) -> None:
        self.store.close()

    # -- frames ------------------------------------------------------------------------------------------

    def _check_parts(self, session: SessionRecord, parts: Mapping[str, bytes]) -> None:
        want = SENSOR_PARTS[session.sensor]
        got = set(parts)
        if got != want:
            raise StoreError(
                f"session {session.id!r} ({session.sensor}) takes frame parts {sorted(want)}, got {sorted(got)}"
            )
        for name, data in parts.items():
            if not isinstance(data, bytes | bytearray | memoryview) or len(data) == 0:
                raise StoreError(f"frame part {name!r} must be non-empty bytes")

    def put_frame(
        self, session_id: str, seq: int, t_ns: int, parts: Mapping[str, bytes], *, in_order: bool = False
    ) -> PutResult:
        """Store a frame durably; idempotent per seq (module docstring).

        Returns ``created`` or ``duplicate`` (same seq, same t_ns and bytes again: no effect); a seq taken by
        other content raises :class:`~.store.ConflictError` naming the session and seq. With ``in_order``
        (what a live stream must follow) a new seq below the session's largest stored one raises
        :class:`~.store.FrameOrderConflict`, and a new seq whose ``t_ns`` is not after that of the largest
        stored seq :class:`~.store.FrameTimeConflict`; either stores nothing. A live stream's stored frames thus
        increase in seq and in time together, so the largest stored seq is the only one to compare with;
        a re-send of any stored seq is answered before either check, so it stays idempotent.
        """
        clock = ThreadClock()
        seq = check_int(seq, "frame seq")
        t_ns = check_int(t_ns, "frame t_ns")
        session = self.store.get_session(session_id, owner=ANY_OWNER)
        self._check_parts(session, parts)
        if session.state != "open":  # refused before writing anything; the insert checks it again
            raise ConflictError(f"session {session_id!r} is {session.state}: it accepts no more frames")
        data = {name: bytes(b) for name, b in parts.items()}
        digest = content_sha256(data)
        path = self.data_dir.segment_path(session_id)
        rel = self.data_dir.relative(path)
        sent = FrameRecord(
            session_id, seq, t_ns, digest, {n: FramePart(rel, len(b)) for n, b in data.items()}
        )
        timings: dict[str, float] = {}
        # One writer of the session's segment at a time, append to row (segment.py): its records are in
        # commit order, so the first live record of a seq is its committed one.
        lock = segment.writer_lock(path)
        t_lock = time.perf_counter()
        with lock:
            t_write = time.perf_counter()
            timings["prepare"] = t_lock - clock.wall0
            timings["queue"] = t_write - t_lock
            stored = self.store.find_frame(session_id, seq)
            if stored is not None:  # a re-send: answer without writing anything
                check_resend(stored, sent)
                return PutResult("duplicate", stored, timings)
            if in_order:  # refuse before writing anything; both are checked again by the insert
                latest = self.store.last_frame_seq(session_id)
                if latest is not None and seq < latest:
                    raise FrameOrderConflict(session_id, seq, latest)
                previous = None if latest is None else self.store.find_frame(session_id, latest)
                if previous is not None and t_ns <= previous.t_ns:
                    raise FrameTimeConflict(session_id, seq, t_ns, previous.seq, previous.t_ns)
            try:
                fd = self._open_segment(session_id, path)
            except OSError as e:
                raise StoreError(f"cannot open the frame segment {path}: {e}") from e
            try:
                try:
                    rec = segment.append(fd, seq, t_ns, digest, data, time.time_ns())
                except OSError as e:
                    raise StoreError(
                        f"cannot write frame seq {seq} of session {session_id!r} to {path}: {e}"
                    ) from e
                timings["write"] = time.perf_counter() - t_write
                record = FrameRecord(
                    session_id,
                    seq,
                    t_ns,
                    digest,
                    {n: FramePart(rel, size, offset) for n, (offset, size) in rec.parts.items()},
                    rec.written_ns,
                )
                status: PutStatus | None = None
                try:
                    # No WAL fsync of its own: the record just flushed is what makes the frame durable, and
                    # recovery re-indexes it should the row be lost with the OS (segment.py).
                    status, stored = self.store.commit_frame(
                        record, in_order=in_order, timings=timings, sync=False
                    )
                finally:
                    if status != "created":  # a duplicate or a failure: this record must never be indexed
                        with contextlib.suppress(OSError):
                            segment.void(fd, rec)
            finally:
                os.close(fd)
        timings.update(clock.totals())
        return PutResult(status, stored, timings)

    def _open_segment(self, session_id: str, path: Path) -> int:
        """The session's segment opened for writing, created (and its name made durable) if missing."""
        try:
            return os.open(path, os.O_RDWR)
        except FileNotFoundError:
            pass
        ensure_dir(path.parent)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        fsync_dir(path.parent)
        return fd

    def read_frame(self, session_id: str, seq: int, *, verify: bool = True) -> FrameData:
        """The stored parts of a frame; with ``verify`` their content digest is checked."""
        record = self.store.get_frame(session_id, seq)
        parts = {name: self._read_part(record, name) for name in record.parts}
        if verify and content_sha256(parts) != record.sha256:
            raise StoreError(
                f"frame seq {seq} of session {session_id!r}: content sha256 does not match the index"
            )
        return FrameData(record, parts)

    def _read_part(self, record: FrameRecord, name: str) -> bytes:
        part = record.parts[name]
        path = self.data_dir.resolve(part.path)
        try:
            return segment.read_span(path, part.offset, part.size)
        except (OSError, segment.SegmentError) as e:
            raise StoreError(
                f"frame seq {record.seq} of session {record.session_id!r}: cannot read its {name}: {e}"
            ) from e

    def part_name(self, record: FrameRecord, name: str) -> str:
        """Where a frame part is, for error messages: ``path[offset:end]``."""
        part = record.parts[name]
        return f"{part.path}[{part.offset}:{part.offset + part.size}] (seq {record.seq} {name})"

    def frame_message(self, record: FrameRecord) -> Frame:
        """A :class:`~slam_service.messages.Frame` whose images are read from disk when loaded (worker side)."""

        def ref(name: str) -> ImageRef | None:
            if name not in record.parts:
                return None
            return ImageRef(self.part_name(record, name), lambda: self._read_part(record, name))

        image = ref("image")
        assert image is not None  # the store requires an image part
        return Frame(t_ns=record.t_ns, seq=record.seq, image=image, right=ref("right"), depth=ref("depth"))

    # -- snapshots and sessions --------------------------------------------------------------------------

    def put_snapshot(self, session_id: str, upto_seq: int, data: bytes) -> SnapshotRecord:
        """Store an engine snapshot covering frames up to ``upto_seq``, file first, then its row."""
        upto_seq = check_int(upto_seq, "snapshot upto_seq", -1)
        snap_dir = self.data_dir.snapshots_dir(session_id)
        self.store.get_session(session_id, owner=ANY_OWNER)
        ensure_dir(snap_dir)
        path = snap_dir / f"{upto_seq:0{_SEQ_DIGITS}d}-{secrets.token_hex(4)}.snap"
        staged = [stage_file(path, data)]

        def publish() -> None:
            os.replace(staged.pop(), path)
            fsync_dir(snap_dir)

        try:
            record, replaced = self.store.commit_snapshot(
                session_id,
                upto_seq,
                self.data_dir.relative(path),
                len(data),
                hashlib.sha256(data).hexdigest(),
                publish,
            )
        finally:
            unlink_quietly(staged)
        if replaced is not None and replaced.path != record.path:
            self.data_dir.resolve(replaced.path).unlink(missing_ok=True)
        return record

    def read_snapshot(self, record: SnapshotRecord) -> bytes:
        data = self.data_dir.resolve(record.path).read_bytes()
        if hashlib.sha256(data).hexdigest() != record.sha256:
            raise StoreError(f"snapshot {record.path}: sha256 does not match the index")
        return data

    def delete_session(self, session_id: str, *, owner: OwnerFilter) -> SessionRecord:
        """Delete the session's rows, then its directory (a crash in between leaves a directory that
        :meth:`recover` removes)."""
        record = self.store.delete_session(session_id, owner=owner)
        shutil.rmtree(self.data_dir.session_dir(session_id), ignore_errors=True)
        segment.forget_writer_lock(self.data_dir.segment_path(session_id))
        if self.data_dir.sessions_dir.is_dir():
            fsync_dir(self.data_dir.sessions_dir)
        return record

    # -- crash recovery ---------------------------------------------------------------------------------

    def recover(self) -> RecoveryReport:
        """Garbage-collect after a crash: temporary files, files without a row, directories of deleted
        sessions; report rows whose files are missing.

        Meant for start-up. Each session is scanned holding its segment's writer lock and the database
        write lock (in put_frame's order), so no put of the session runs meanwhile; an open session's frame
        segment is re-indexed first (``_reindex``).
        """
        report = RecoveryReport()
        if not self.data_dir.sessions_dir.is_dir():
            return report
        for d in sorted(self.data_dir.sessions_dir.iterdir()):
            lock = segment.writer_lock(d / "frames" / SEGMENT_NAME)
            with lock, self.store.write():
                if d.name in self.store.session_ids():
                    self._recover_session(d.name, report)
                    continue
                if d.is_dir():
                    shutil.rmtree(d)
                else:
                    d.unlink()
                report.removed_session_dirs.append(self.data_dir.relative(d))
        fsync_dir(self.data_dir.sessions_dir)
        return report

    def _reindex(self, session_id: str, report: RecoveryReport) -> None:
        """Index the records of the session's segment that have no row, then cut off a torn tail.

        A record is indexed when it is the first live record of a seq without a row, the session is open
        and its bytes match its digest. (In a closed session every acknowledged row is durable: closing is
        a synchronous commit after them.) A record whose bytes do not match may be a write that failed and
        could not be taken back, with whole records appended after its partial bytes: the scan resumes
        just after its start. The tail is cut after the last whole record, never below a stored row's
        bytes."""
        path = self.data_dir.segment_path(session_id)
        if not path.is_file():
            return
        rel = self.data_dir.relative(path)
        rows = self.store.list_frames(session_id)
        needed = max((p.offset + p.size for f in rows for p in f.parts.values() if p.path == rel), default=0)
        indexed = {f.seq for f in rows}
        reindex = self.store.get_session(session_id, owner=ANY_OWNER).state == "open"
        records, gaps = segment.scan(path)
        end, i = 0, 0
        while i < len(records):
            rec = records[i]
            i += 1
            if not reindex or not rec.live or rec.seq in indexed:
                end = max(end, rec.end)
                continue
            record = FrameRecord(
                session_id,
                rec.seq,
                rec.t_ns,
                rec.sha256,
                {n: FramePart(rel, size, offset) for n, (offset, size) in rec.parts.items()},
                rec.written_ns,
            )
            try:
                data = {n: self._read_part(record, n) for n in record.parts}
            except StoreError as e:
                report.unreadable.append(f"{rel}: seq {rec.seq}: {e}")
                continue
            if content_sha256(data) != rec.sha256:
                report.unreadable.append(
                    f"{rel}: seq {rec.seq} at {rec.offset}: bytes do not match the digest"
                )
                records[i:], more = segment.scan(path, start=rec.offset + 1)
                gaps += more
                continue
            indexed.add(rec.seq)  # the first live record of a seq is the one that was committed
            self.store.commit_frame(record)
            report.reindexed.append(f"{rel}: seq {rec.seq}")
            end = max(end, rec.end)
        for offset, length in sorted(set(gaps)):
            report.unreadable.append(f"{rel}: {length} bytes at {offset} are not a record (skipped)")
        end = max(end, needed)
        size = path.stat().st_size
        if size > end:
            with open(path, "r+b") as f:
                f.truncate(end)
                os.fsync(f.fileno())
            report.truncated.append(f"{rel}: {size - end} bytes at {end}")

    def _recover_session(self, session_id: str, report: RecoveryReport) -> None:
        self._reindex(session_id, report)
        referenced: dict[str, int] = {}
        for f in self.store.list_frames(session_id):
            for p in f.parts.values():
                referenced[p.path] = max(referenced.get(p.path, 0), p.offset + p.size)
        for s in self.store.list_snapshots(session_id):
            referenced[s.path] = s.size
        session_dir = self.data_dir.session_dir(session_id)
        for sub in ("frames", "snapshots", "logs", "exports"):
            directory = session_dir / sub
            if not directory.is_dir():
                continue
            changed = False
            for path in sorted(directory.iterdir()):
                rel = self.data_dir.relative(path)
                if is_temporary(path):
                    report.removed_temporary.append(rel)
                elif sub in ("frames", "snapshots") and rel not in referenced:
                    report.removed_orphans.append(rel)
                else:
                    continue
                path.unlink()
                changed = True
            if changed:
                fsync_dir(directory)
        for rel, size in referenced.items():
            path = self.data_dir.resolve(rel)
            if not path.is_file():
                report.missing.append(f"{rel}: missing")
            elif path.stat().st_size < size:
                report.missing.append(f"{rel}: {path.stat().st_size} bytes, the index needs {size}")
