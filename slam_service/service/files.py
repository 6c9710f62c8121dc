"""The data directory and durable frame / snapshot files (issue 3, "Embedded default"; DESIGN.md, "Durability").

Layout under ``DATA_DIR``::

    slam.db (+ -wal, -shm)                  the SQLite index (store.Store)
    sessions/<id>/frames/<seq>.<part>.<digest>.<ext>   frame parts: image | right | depth; digest: the
                                             frame's content digest (16 hex digits); ext sniffed (png, ...)
    sessions/<id>/snapshots/<upto_seq>-<token>.snap   engine snapshots (unique names: never overwritten)
    sessions/<id>/logs/                      worker process logs (text); sample logs are rows in the store
    sessions/<id>/exports/                   trajectories, maps, metrics written for download

``<seq>`` is zero-padded to 10 digits so that a listing sorts. Durability rule: a frame is acknowledged
only after its bytes are fsynced and its row is committed. ``put_frame`` writes each part to a temporary
file in the target directory and fsyncs it, renames it to its final name and fsyncs the directory, and
only then inserts the row (one autocommit statement: write lock, insert, WAL fsync); so a committed row
always has its files, and a crash leaves at worst files without a row (or temporary files), which
:meth:`FrameStore.recover` removes. Because a file is named by its frame's content, two puts of one seq
publish the same name only with the same bytes: whichever row wins, its files are the ones in place, and
a loser removes only the files no row names. Nothing but the insert itself runs under the database write
lock (files used to be renamed and the directory fsynced under it, which made every other put wait for
that and for the holder's turn on a CPU).
"""

from __future__ import annotations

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
from slam_service.service.store import (
    ANY_OWNER,
    SESSION_ID_PATTERN,
    FrameOrderConflict,
    FramePart,
    FrameRecord,
    OwnerFilter,
    PutStatus,
    SessionRecord,
    SnapshotRecord,
    Store,
    StoreError,
    check_int,
    check_resend,
)

DB_NAME: Final = "slam.db"
_TMP_MARK: Final = ".tmp-"
_SEQ_DIGITS: Final = 10
_NAME_DIGEST: Final = 16  # hex digits of the frame's content digest in its file names

# The parts a frame of each sensor carries (issue 3: `image`, plus `right` or `depth` by sensor).
SENSOR_PARTS: Final[Mapping[str, frozenset[str]]] = {
    "mono": frozenset({"image"}),
    "mono-inertial": frozenset({"image"}),
    "stereo": frozenset({"image", "right"}),
    "stereo-inertial": frozenset({"image", "right"}),
    "rgbd": frozenset({"image", "depth"}),
}
assert set(SENSOR_PARTS) == set(get_args(SensorKind))

# Magic numbers of the image encodings a client may send; anything else is stored as .bin.
_MAGIC: Final = (
    (b"\x89PNG\r\n\x1a\n", "png"),
    (b"\xff\xd8\xff", "jpg"),
    (b"II*\x00", "tiff"),
    (b"MM\x00*", "tiff"),
    (b"BM", "bmp"),
    (b"P5", "pgm"),
    (b"P6", "ppm"),
    (b"RIFF", "webp"),
)


def sniff_extension(data: bytes) -> str:
    """File extension for encoded image bytes, from their magic number (the bytes are not decoded)."""
    for magic, ext in _MAGIC:
        if data.startswith(magic):
            return ext
    return "bin"


def content_sha256(parts: Mapping[str, bytes]) -> str:
    """The frame's content digest: sha256 over ``name NUL len(8 bytes, big endian) bytes`` of each part,
    parts in name order (unambiguous framing: no two different part sets hash the same input)."""
    h = hashlib.sha256()
    for name in sorted(parts):
        data = parts[name]
        h.update(name.encode("ascii") + b"\0" + len(data).to_bytes(8, "big"))
        h.update(data)
    return h.hexdigest()


def fsync_dir(path: Path) -> None:
    """fsync a directory, making the names created, renamed or removed in it durable."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def ensure_dir(path: Path) -> None:
    """Create ``path`` and its missing parents, fsyncing each new directory's parent."""
    if path.is_dir():
        return
    ensure_dir(path.parent)
    try:
        path.mkdir()
    except FileExistsError:
        if not path.is_dir():
            raise
        return
    fsync_dir(path.parent)


def _stage(path: Path, data: bytes) -> Path:
    """Write ``data`` to a fresh temporary file beside ``path`` and fsync it; returns the temporary path."""
    tmp = path.with_name(f".{path.name}{_TMP_MARK}{secrets.token_hex(6)}")
    with open(tmp, "xb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    return tmp


def _unlink_quietly(paths: list[Path]) -> None:
    for p in paths:
        p.unlink(missing_ok=True)


def write_durable(path: str | Path, data: bytes) -> None:
    """Atomically replace ``path`` by ``data``: temp file in the same directory, flush + fsync, os.replace,
    fsync the directory. A crash leaves the old content or the new one, never a mix."""
    path = Path(path)
    ensure_dir(path.parent)
    tmp = _stage(path, data)
    try:
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def is_temporary(path: Path) -> bool:
    return path.name.startswith(".") and _TMP_MARK in path.name


class DataDir:
    """Paths of the data directory (module docstring); session ids are checked, so no path escapes it."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).resolve()

    @property
    def db_path(self) -> Path:
        return self.root / DB_NAME

    @property
    def sessions_dir(self) -> Path:
        return self.root / "sessions"

    def session_dir(self, session_id: str) -> Path:
        if not SESSION_ID_PATTERN.fullmatch(session_id):
            raise StoreError(f"session id must match {SESSION_ID_PATTERN.pattern}, got {session_id!r}")
        return self.sessions_dir / session_id

    def frames_dir(self, session_id: str) -> Path:
        return self.session_dir(session_id) / "frames"

    def frame_path(self, session_id: str, seq: int, part: str, ext: str, digest: str) -> Path:
        """``<seq>.<part>.<digest[:16]>.<ext>``: named by the frame's content digest (module docstring)."""
        return self.frames_dir(session_id) / f"{seq:0{_SEQ_DIGITS}d}.{part}.{digest[:_NAME_DIGEST]}.{ext}"

    def snapshots_dir(self, session_id: str) -> Path:
        return self.session_dir(session_id) / "snapshots"

    def logs_dir(self, session_id: str) -> Path:
        return self.session_dir(session_id) / "logs"

    def exports_dir(self, session_id: str) -> Path:
        return self.session_dir(session_id) / "exports"

    def relative(self, path: Path) -> str:
        """``path`` relative to the root, as stored in the database (the data directory may move)."""
        return path.relative_to(self.root).as_posix()

    def resolve(self, relative: str) -> Path:
        path = (self.root / relative).resolve()
        if not path.is_relative_to(self.root):
            raise StoreError(f"stored path {relative!r} escapes the data directory {self.root}")
        return path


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
        other content raises :class:`~.store.ConflictError` naming the session and seq. With ``in_order`` a
        new seq below the session's largest stored one raises :class:`~.store.FrameOrderConflict` (and
        stores nothing): what a live stream must follow.
        """
        clock = ThreadClock()
        seq = check_int(seq, "frame seq")
        t_ns = check_int(t_ns, "frame t_ns")
        session = self.store.get_session(session_id, owner=ANY_OWNER)
        self._check_parts(session, parts)
        data = {name: bytes(b) for name, b in parts.items()}
        digest = content_sha256(data)
        paths = {
            name: self.data_dir.frame_path(session_id, seq, name, sniff_extension(b), digest)
            for name, b in data.items()
        }
        record = FrameRecord(
            session_id,
            seq,
            t_ns,
            digest,
            {name: FramePart(self.data_dir.relative(p), len(data[name])) for name, p in paths.items()},
        )
        stored = self.store.find_frame(session_id, seq)
        if stored is not None:  # a re-send: answer without writing anything
            check_resend(stored, record)
            return PutResult("duplicate", stored)
        if in_order:  # refuse before writing anything; checked again under the write lock
            latest = self.store.last_frame_seq(session_id)
            if latest is not None and seq < latest:
                raise FrameOrderConflict(session_id, seq, latest)
        frames_dir = self.data_dir.frames_dir(session_id)
        ensure_dir(frames_dir)
        staged: list[Path] = []
        published: list[Path] = []
        timings: dict[str, float] = {}
        t_write = time.perf_counter()
        timings["prepare"] = t_write - clock.wall0
        status: PutStatus | None = None
        try:
            for name, path in paths.items():
                staged.append(_stage(path, data[name]))
            t_publish = time.perf_counter()
            timings["write"] = t_publish - t_write
            for tmp, path in zip(staged, paths.values(), strict=True):
                os.replace(tmp, path)
                published.append(path)
            staged.clear()
            fsync_dir(frames_dir)
            timings["publish"] = time.perf_counter() - t_publish

            def files_in_place() -> None:  # recover() removes files without a row under the same gate
                gone = [str(p) for p in published if not p.is_file()]
                if gone:
                    raise StoreError(f"frame seq {seq} of session {session_id!r}: {gone} removed; retry")

            status, stored = self.store.commit_frame(
                record, in_order=in_order, check=files_in_place, timings=timings
            )
        except OSError as e:
            raise StoreError(f"cannot write frame seq {seq} of session {session_id!r}: {e}") from e
        finally:
            _unlink_quietly(staged)  # a failed write
            if status != "created" and published:
                self._drop_unreferenced(session_id, seq, published)
        timings.update(clock.totals())
        return PutResult(status, stored, timings)

    def _drop_unreferenced(self, session_id: str, seq: int, paths: list[Path]) -> None:
        """Remove the files a put published but did not commit, unless the stored row of its seq names them
        (a duplicate has the same content, hence the same names). Under the writer gate, so a concurrent put
        of the same content cannot commit a row whose files this removes meanwhile."""
        with self.store.write():
            try:
                stored = self.store.find_frame(session_id, seq)
            except StoreError:
                stored = None
            keep = set() if stored is None else {p.path for p in stored.parts.values()}
            _unlink_quietly([p for p in paths if self.data_dir.relative(p) not in keep])

    def read_frame(self, session_id: str, seq: int, *, verify: bool = True) -> FrameData:
        """The stored parts of a frame; with ``verify`` their sizes and content digest are checked."""
        record = self.store.get_frame(session_id, seq)
        parts = {}
        for name, part in record.parts.items():
            path = self.data_dir.resolve(part.path)
            try:
                parts[name] = path.read_bytes()
            except OSError as e:
                raise StoreError(f"frame seq {seq} of session {session_id!r}: cannot read {path}: {e}") from e
            if verify and len(parts[name]) != part.size:
                raise StoreError(f"{path} has {len(parts[name])} bytes, the index says {part.size}")
        if verify and content_sha256(parts) != record.sha256:
            raise StoreError(
                f"frame seq {seq} of session {session_id!r}: content sha256 does not match the index"
            )
        return FrameData(record, parts)

    def frame_message(self, record: FrameRecord) -> Frame:
        """A :class:`~slam_service.messages.Frame` whose images are read from disk when loaded (worker side)."""

        def ref(name: str) -> ImageRef | None:
            part = record.parts.get(name)
            if part is None:
                return None
            path = self.data_dir.resolve(part.path)
            return ImageRef(str(path), path.read_bytes)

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
        staged = [_stage(path, data)]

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
            _unlink_quietly(staged)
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
        if self.data_dir.sessions_dir.is_dir():
            fsync_dir(self.data_dir.sessions_dir)
        return record

    # -- crash recovery ---------------------------------------------------------------------------------

    def recover(self) -> RecoveryReport:
        """Garbage-collect after a crash: temporary files, files without a row, directories of deleted
        sessions; report rows whose files are missing.

        Meant for start-up. Each session is scanned under the database write lock, so it cannot delete
        the files of a put committing concurrently (a put staged before the scan may fail and be retried).
        """
        report = RecoveryReport()
        if not self.data_dir.sessions_dir.is_dir():
            return report
        for d in sorted(self.data_dir.sessions_dir.iterdir()):
            with self.store.write():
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

    def _recover_session(self, session_id: str, report: RecoveryReport) -> None:
        referenced: dict[str, int] = {}
        for f in self.store.list_frames(session_id):
            referenced.update({p.path: p.size for p in f.parts.values()})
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
            elif path.stat().st_size != size:
                report.missing.append(f"{rel}: {path.stat().st_size} bytes, the index says {size}")
