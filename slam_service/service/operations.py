"""Batch uploads as long-running operations (``POST /v1/uploads``; AIP-151): the :class:`OperationRunner`.

An upload (an archive of a TUM RGB-D, EuRoC or KITTI sequence, the sensor, an optional format and
camera.yaml; received in :mod:`~slam_service.service.upload_staging`) becomes an ordinary session, in
background threads (never on the event loop):

- ``unpacking``: :func:`slam_service.io.sequence.open_sequence` opens the archive in place within the
  :class:`~slam_service.io.sequence_source.ArchiveLimits` (path traversal, links, zip bombs, sizes),
  detects the layout and reads the calibration (the camera part, else the layout's own); the session's
  setup is :func:`~slam_service.service.upload_input.session_setup`.
- ``tracking``: every frame's encoded bytes go through ``SessionManager.put_frame`` (fsynced, committed,
  then ingested by the session's worker, which decodes them: this process never does); the runner stays
  at most ``max_ahead`` frames ahead of the worker, so cancelling stops the work soon and ``fps`` is the
  pipeline's rate. IMU samples of an inertial sensor are appended to the store first (the session's worker
  fuses them for the sensors of ``session_setup.FUSED_IMU_SENSORS``, as ``slam-service run`` does).
- the sequence's ground truth, if it has one, is stored as the session's, as ``PUT .../ground-truth``
  would: its metrics answer like any session's.
- once every frame is processed the operation finishes with ``response {session_id}`` (stage ``finished``)
  and the session is closed in the same transaction: it holds the upload's result, so a later frame or
  sample sent to it is refused (409, "session ... is closed"); or with ``error {code, message}``
  (google.rpc codes; the stage says where it stopped). The stages ``optimizing`` and ``exporting`` of
  ``api.schemas.OperationStage`` are not used: the engine runs no final optimisation and writes no files.

Crash safety. The upload's files are renamed into ``uploads/<op>/`` right after the operation's row is
committed; the session's id is the operation's id, so a restarted runner finds it.
:meth:`OperationRunner.start` (at start-up) resumes every unfinished operation: frames already stored are
not stored again (the session's worker replays them, ``SessionManager``), the rest follow; a crash in the
instant between the row's commit and the rename leaves an operation without its files, which fails with
``ABORTED``.
Cancelling (``request_cancel``) is cooperative: checked between frames and while waiting for the worker.
Deleting the session mid-run stops its worker at once (``SessionManager.session_deleted``); the runner
stops at its next call to the manager and the operation ends ``cancelled``, its error naming the deleted
session. The upload's folder is removed once the operation is done.

The runner is one module past 500 lines because its stages share the private stop, cancel and
session-deleted exits and the store updates that end every operation exactly once.

The runner also runs the ``finish`` operations of live sessions (``POST /v1/sessions/{id}:finish``,
:meth:`OperationRunner.finish`; the job is :mod:`~slam_service.service.finish`) in a thread of their own,
so that a final bundle adjustment does not wait behind a long upload; they resume at start-up as uploads do.

This module imports neither gtsam nor OpenCV (the API process imports it).
"""

from __future__ import annotations

import json
import logging
import queue
import shutil
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Final, Literal, Protocol, TypeVar, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from slam_service.io.sequence import Sequence, SequenceError, open_sequence
from slam_service.io.sequence_source import ArchiveError, ArchiveLimits
from slam_service.messages import SensorKind
from slam_service.service import results
from slam_service.service.durable import fsync_dir, write_durable
from slam_service.service.engine import (
    EngineError,
    EngineStatus,
    EngineTimeout,
    SessionSetup,
    WorkerDied,
)
from slam_service.service.files import FrameStore, PutResult
from slam_service.service.finish import FINISH_KIND, FinishSessions, FinishStopped, request_finish, run_finish
from slam_service.service.session_errors import CapacityError, SessionError
from slam_service.service.session_setup import SampleStreamName
from slam_service.service.store import (
    ANY_OWNER,
    NotFoundError,
    OperationRecord,
    OwnerFilter,
    SessionRecord,
    StoreError,
)
from slam_service.service.upload_errors import (
    ABORTED,
    CANCELLED,
    FAILED_PRECONDITION,
    INTERNAL,
    INVALID_ARGUMENT,
    UploadError,
)
from slam_service.service.upload_input import frame_parts, session_setup
from slam_service.service.upload_job import Stage, UploadJob
from slam_service.service.upload_staging import (
    ARCHIVE_DIR,
    CAMERA_NAME,
    KIND,
    UPLOADS_DIR,
    RequestedFormat,
    StagedUpload,
    UploadFolders,
    initial_metadata,
    member_names,
)

log = logging.getLogger(__name__)

_IMU_BATCH: Final = 50_000

_T = TypeVar("_T")


class _Stopped(Exception):
    """The runner is shutting down: leave the operation unfinished (it resumes at the next start)."""


class _Cancelled(Exception):
    """``POST :cancel`` was received."""


class _SessionDeleted(Exception):
    """The operation's session was deleted (``DELETE /v1/sessions/{id}``) while it ran."""


@runtime_checkable
class BatchSessions(FinishSessions, Protocol):
    """What the runner needs of the session manager (``sessions.SessionManager`` has it)."""

    def session_created(self, session: SessionRecord) -> None: ...

    def put_frame(self, session_id: str, seq: int, t_ns: int, parts: Mapping[str, bytes]) -> PutResult: ...

    def status(self, session_id: str) -> EngineStatus: ...

    def wait_processed(
        self, session_id: str, seq: int | None = None, timeout: float = 60.0
    ) -> EngineStatus: ...


SetupValidator = Callable[[dict[str, Any]], dict[str, Any]]
"""The session setup document -> the document to store (defaults resolved); raises :class:`UploadError`."""
FrameCheck = Callable[[dict[str, Any], Mapping[str, bytes]], None]
"""Checks a frame's encoded parts against the setup (image headers, pixel limit); raises :class:`UploadError`."""


def _default_validate(doc: dict[str, Any]) -> dict[str, Any]:
    try:
        SessionSetup.from_document(doc)
    except EngineError as e:
        raise UploadError(INVALID_ARGUMENT, f"the sequence's calibration is not usable: {e}") from None
    return doc


# -------------------------------------------------------------------------------------------- runner
class OperationRunner:
    """Runs upload operations in ``max_parallel`` background threads (module docstring).

    ``validate_setup`` and ``check_frame`` come from the API (its session schema and image header checks),
    ``on_frame`` counts acknowledged frames; ``limits`` bound the archives. Start with :meth:`start` (which
    resumes unfinished operations), stop with :meth:`shutdown`."""

    def __init__(
        self,
        frames: FrameStore,
        sessions: BatchSessions,
        *,
        limits: ArchiveLimits | None = None,
        validate_setup: SetupValidator | None = None,
        check_frame: FrameCheck | None = None,
        on_frame: Callable[[PutResult], None] | None = None,
        max_parallel: int = 1,
        max_ahead: int = 16,
        poll_s: float = 0.25,
        capacity_retry_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if max_parallel < 1 or max_ahead < 1 or not poll_s > 0:
            raise ValueError("max_parallel and max_ahead must be >= 1 and poll_s > 0")
        self.frames = frames
        self.store = frames.store
        self.sessions = sessions
        self.limits = limits if limits is not None else ArchiveLimits()
        self.validate_setup: SetupValidator = validate_setup or _default_validate
        self.check_frame = check_frame
        self.on_frame = on_frame
        self.max_parallel = max_parallel
        self.max_ahead = max_ahead
        self.poll_s = poll_s
        self.capacity_retry_s = capacity_retry_s
        self.clock = clock
        self.folders = UploadFolders(frames.data_dir.root / UPLOADS_DIR)
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._finish_queue: queue.Queue[str | None] = queue.Queue()  # finish operations (module docstring)
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._queued: set[str] = set()

    # --- lifecycle -------------------------------------------------------------------------------------

    def start(self) -> list[str]:
        """Remove leftovers, start the threads and resume every unfinished operation (oldest first);
        returns the ids resumed."""
        if self._threads:
            return []
        self._stop.clear()
        self._cleanup()
        loops = [(f"upload-runner-{i}", self._queue) for i in range(self.max_parallel)]
        for name, q in [*loops, ("finish-runner", self._finish_queue)]:
            t = threading.Thread(target=self._loop, args=(q,), name=name, daemon=True)
            t.start()
            self._threads.append(t)
        unfinished = self.store.list_operations(owner=ANY_OWNER, states=("pending", "running"))
        resumed = [op for op in unfinished if op.kind in (KIND, FINISH_KIND)]
        for op in resumed:
            self._enqueue(op.id, op.kind)
        if resumed:
            names = ", ".join(f"{op.id} ({op.kind})" for op in resumed)
            log.info("resuming %d unfinished operations: %s", len(resumed), names)
        return [op.id for op in resumed]

    def shutdown(self, timeout_s: float = 60.0) -> None:
        """Stop after the frame in flight; unfinished operations stay so and resume at the next start."""
        self._stop.set()
        for _ in self._threads:  # one stop marker per thread in each queue: enough for every thread
            self._queue.put(None)
            self._finish_queue.put(None)
        deadline = time.monotonic() + timeout_s
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
            if t.is_alive():
                log.warning("upload runner thread %s did not stop within %g s", t.name, timeout_s)
        self._threads = []

    def __enter__(self) -> OperationRunner:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()

    def _cleanup(self) -> None:
        """Remove staging folders (interrupted uploads) and the folders of finished or unknown operations."""
        root = self.folders.root
        if not root.is_dir():
            return
        unfinished = {
            op.id for op in self.store.list_operations(owner=ANY_OWNER, states=("pending", "running"))
        }
        changed = False
        for entry in root.iterdir():
            if entry.name in unfinished and entry.is_dir():
                continue
            log.info("removing leftover upload files %s", entry)
            if entry.is_dir():
                shutil.rmtree(entry, ignore_errors=True)
            else:
                entry.unlink(missing_ok=True)
            changed = True
        if changed:
            fsync_dir(root)

    # --- receiving an upload (the API's request handler calls these from worker threads) --------------

    def stage(self) -> StagedUpload:
        """A fresh staging folder for an upload being received."""
        return self.folders.stage()

    def discard(self, staged: StagedUpload) -> None:
        """Remove a staging folder (the request failed, or it repeated an idempotent request)."""
        self.folders.discard(staged)

    def submit(
        self,
        staged: StagedUpload,
        *,
        archive_name: str | None,
        sensor: SensorKind,
        format: RequestedFormat,
        owner_key_id: str | None,
        odometry: bool = False,
        gps: bool = False,
        idempotency_key: str | None = None,
        request_sha256: str | None = None,
    ) -> tuple[OperationRecord, bool]:
        """Create the operation for a fully received upload and queue it; ``(operation, created)``.

        ``archive_name`` is the client's file name (reduced by :func:`safe_filename`: it names the session
        and the archive in error messages). With an idempotency key already used by this owner for the
        same request, the existing operation is returned (``created`` False) and the staging folder is
        discarded; a different request under the same key raises ``store.ConflictError``."""
        try:
            if not staged.spool_path.is_file():
                raise UploadError(INVALID_ARGUMENT, "the upload has no archive")
            metadata = initial_metadata(sensor, format, odometry=odometry, gps=gps)
            self.folders.seal(staged, archive_name)
        except BaseException:
            self.discard(staged)
            raise
        try:
            op, created = self.store.create_operation(
                KIND,
                metadata,
                owner_key_id=owner_key_id,
                idempotency_key=idempotency_key,
                request_sha256=request_sha256,
            )
        except BaseException:
            self.discard(staged)
            raise
        if not created:
            self.discard(staged)
            return op, False
        self.folders.place(staged, op.id)
        self._enqueue(op.id, KIND)
        return op, True

    def cancel(self, op_id: str, *, owner: OwnerFilter) -> OperationRecord:
        """Ask an operation to stop (cooperative); a finished one is unchanged."""
        return self.store.request_cancel(op_id, owner=owner)

    def finish(self, session_id: str, *, owner: OwnerFilter) -> tuple[OperationRecord, bool]:
        """The session's finish operation (``finish.request_finish``: created and the session closed, or the
        existing one), queued unless done; ``(operation, created)``."""
        op, created = request_finish(self.store, session_id, owner=owner)
        if not op.done:
            self._enqueue(op.id, FINISH_KIND)
        return op, created

    def _enqueue(self, op_id: str, kind: str) -> None:
        with self._lock:
            if op_id in self._queued:
                return
            self._queued.add(op_id)
        (self._finish_queue if kind == FINISH_KIND else self._queue).put(op_id)

    def _loop(self, jobs: queue.Queue[str | None]) -> None:
        while True:
            op_id = jobs.get()
            if op_id is None or self._stop.is_set():
                return
            try:
                self.run_operation(op_id)
            except Exception:  # the runner outlives any one operation
                log.exception("upload operation %s: the runner failed", op_id)
            finally:
                with self._lock:
                    self._queued.discard(op_id)

    # --- running one operation -------------------------------------------------------------------------

    def run_operation(self, op_id: str) -> OperationRecord:
        """Run (or resume) operation ``op_id`` to its end, or until :meth:`shutdown`; returns its record."""
        op = self.store.get_operation(op_id, owner=ANY_OWNER)
        if op.done:
            return op
        if op.kind == FINISH_KIND:
            try:
                run_finish(op, self.frames, self.sessions, self._stop)
            except FinishStopped as e:
                log.info(
                    "finish operation %s: stopped with the server (%s); it resumes at the next start",
                    op_id,
                    e,
                )
            return self.store.get_operation(op_id, owner=ANY_OWNER)
        job = UploadJob(op, self.clock)
        try:
            if op.cancel_requested:
                raise _Cancelled
            self._run(op, job)
        except _Stopped:
            log.info("upload operation %s: stopped with the server; it resumes at the next start", op_id)
            return self.store.get_operation(op_id, owner=ANY_OWNER)
        except _SessionDeleted:
            done = job.metadata.get("frames_done", 0)
            total = job.metadata.get("frames_total")
            sid = job.metadata.get("session_id") or op_id
            message = (
                f"cancelled: session {sid!r} was deleted while the upload ran (after {done} of {total} "
                "frames); its worker was stopped and nothing of the upload is kept"
            )
            log.info("upload operation %s: %s", op_id, message)
            self._finish(job, "cancelled", error={"code": CANCELLED, "message": message})
        except _Cancelled:
            done = job.metadata.get("frames_done", 0)
            total = job.metadata.get("frames_total")
            sid = job.metadata.get("session_id")
            where = f" after {done} of {total} frames" if total is not None else ""
            kept = f"; session {sid} keeps the frames processed so far" if sid else ""
            self._finish(job, "cancelled", error={"code": CANCELLED, "message": f"cancelled{where}{kept}"})
        except UploadError as e:
            log.info("upload operation %s failed: %s", op_id, e.message)
            self._finish(job, "failed", error={"code": e.code, "message": e.message})
        except Exception as e:
            if self._stop.is_set():  # e.g. the store closed under us at shutdown: resume later
                log.info("upload operation %s: interrupted by shutdown (%s)", op_id, e)
                return self.store.get_operation(op_id, owner=ANY_OWNER)
            log.exception("upload operation %s: unexpected error", op_id)
            self._finish(job, "failed", error={"code": INTERNAL, "message": f"{type(e).__name__}: {e}"})
        return self.store.get_operation(op_id, owner=ANY_OWNER)

    def _run(self, op: OperationRecord, job: UploadJob) -> None:
        directory = self.folders.path(op.id)
        archives = sorted((directory / ARCHIVE_DIR).iterdir()) if (directory / ARCHIVE_DIR).is_dir() else []
        if len(archives) != 1:
            raise UploadError(
                ABORTED,
                "the server stopped before the uploaded archive was stored; upload it again "
                "(with a new Idempotency-Key)",
            )
        archive = archives[0]
        camera = directory / CAMERA_NAME
        sensor: SensorKind = job.metadata["sensor"]
        self._update(job, stage="unpacking", state="running")
        try:
            seq = open_sequence(
                archive,
                format=job.metadata.get("format") or "auto",
                camera=camera if camera.is_file() else None,
                limits=self.limits,
            )
        except (ArchiveError, SequenceError) as e:
            raise UploadError(INVALID_ARGUMENT, member_names(str(e), directory)) from None
        with seq:
            if not seq.frame_list:
                raise UploadError(
                    INVALID_ARGUMENT, f"{archive.name}: the {seq.format} sequence has no frames"
                )
            # the JSON round trip makes the setup compare equal to the stored one when resuming
            aiding = job.metadata.get("aiding") or {}
            odometry, gps = bool(aiding.get("odometry")), bool(aiding.get("gps"))
            setup = session_setup(seq, sensor, odometry=odometry, gps=gps)
            setup = json.loads(json.dumps(self.validate_setup(setup)))
            job.metadata.update(format=seq.format, frames_total=len(seq.frame_list))
            sid = self._session(op, job, setup)
            self._store_ground_truth(sid, seq)
            if sensor.endswith("-inertial"):
                self._append_imu(job, sid, seq)
            if odometry:
                odo = seq.odometry()
                t = np.array([s.t_ns for s in odo], dtype=np.int64)
                self._append(job, sid, "odometry", t, np.array([[s.v, s.omega] for s in odo]).reshape(-1, 2))
            if gps:
                fixes = seq.gps()
                t = np.array([s.t_ns for s in fixes], dtype=np.int64)
                values = np.array([[*s.p_w, s.sigma] for s in fixes]).reshape(-1, 4)
                self._append(job, sid, "gps", t, values)
            self._update(job, stage="tracking")
            self._track(job, sid, seq, sensor, setup, directory)
        job.metadata.update(stage="finished", frames_done=job.metadata["frames_total"])
        self._finish(job, "succeeded", response={"session_id": sid}, close_session=sid)

    def _store_ground_truth(self, sid: str, seq: Sequence) -> None:
        """Store the sequence's ground truth as the session's (what ``PUT .../ground-truth`` stores), so
        that its metrics answer: the left camera's ``T_w_c``, as ``Sequence.ground_truth_cam0`` gives
        ``slam-service run``. One already there (a resumed operation's, or the client's) is kept."""
        gt = seq.ground_truth_cam0()
        if gt is None:
            return
        path = results.ground_truth_path(self.frames.data_dir.exports_dir(sid))
        if not path.is_file():
            write_durable(path, results.ground_truth_tum(gt))

    def _session(self, op: OperationRecord, job: UploadJob, setup: dict[str, Any]) -> str:
        """The operation's session: created (id = the operation's id) or, on resume, found again."""
        sid = op.id
        try:
            record = self.store.get_session(sid, owner=ANY_OWNER)
        except NotFoundError:
            record = self.store.create_session(
                setup["sensor"], setup, owner_key_id=op.owner_key_id, session_id=sid
            )
            try:
                self._while_full(op.id, lambda: self.sessions.session_created(record))
            except (SessionError, EngineError) as e:
                self.frames.delete_session(sid, owner=ANY_OWNER)
                # the pipeline refusing the sequence's setup is the upload's fault; a dying worker is not
                died = isinstance(e, WorkerDied) or isinstance(e.__cause__, WorkerDied)
                raise UploadError(
                    INTERNAL if died else INVALID_ARGUMENT, f"the session cannot start: {e}"
                ) from None
            except BaseException:
                self.frames.delete_session(sid, owner=ANY_OWNER)
                raise
        else:
            if record.owner_key_id != op.owner_key_id:
                raise UploadError(INTERNAL, f"session {sid!r} exists with another owner")
            if record.setup != setup:
                raise UploadError(
                    INTERNAL, f"session {sid!r} exists with another setup than the upload's sequence gives"
                )
            if record.state != "open":
                raise UploadError(FAILED_PRECONDITION, f"session {sid!r} is {record.state}")
        job.metadata["session_id"] = sid
        self._update(job, force=True, session_id=sid)
        return sid

    def _append_imu(self, job: UploadJob, sid: str, seq: Sequence) -> None:
        """Store the sequence's IMU samples."""
        self._append(job, sid, "imu", seq.imu_t_ns, np.concatenate([seq.imu_gyro, seq.imu_accel], axis=1))

    def _append(
        self,
        job: UploadJob,
        sid: str,
        stream: SampleStreamName,
        t_ns: NDArray[np.int64],
        values: NDArray[np.float64],
    ) -> None:
        """Store one sample stream of the sequence in batches (a re-append after a restart is a no-op:
        store.append_samples)."""
        for i in range(0, len(t_ns), _IMU_BATCH):
            self._check(job.id)
            try:
                self.store.append_samples(sid, stream, t_ns[i : i + _IMU_BATCH], values[i : i + _IMU_BATCH])
            except NotFoundError:
                raise _SessionDeleted from None

    def _track(
        self,
        job: UploadJob,
        sid: str,
        seq: Sequence,
        sensor: SensorKind,
        setup: dict[str, Any],
        directory: Path,
    ) -> None:
        frames = seq.frame_list
        last = self.store.last_frame_seq(sid)
        start = 0 if last is None else last + 1
        if start:
            log.info("upload operation %s: frames 0..%d are stored; resuming at %d", job.id, last, start)
        for k in range(start, len(frames)):
            self._check(job.id)
            try:
                parts = frame_parts(frames[k], sensor)
            except ArchiveError as e:
                raise UploadError(INVALID_ARGUMENT, member_names(str(e), directory)) from None
            if self.check_frame is not None:
                try:
                    self.check_frame(setup, parts)
                except UploadError as e:
                    raise UploadError(
                        e.code, f"frame {k} ({member_names(frames[k].image.name, directory)}): {e}"
                    ) from None
            result = self._put(job.id, sid, k, frames[k].t_ns, parts)
            if self.on_frame is not None:
                self.on_frame(result)
            if k >= self.max_ahead:
                self._wait(job, sid, k - self.max_ahead)
            else:
                self._progress(job, sid)
        self._wait(job, sid, len(frames) - 1)

    def _while_full(self, op_id: str, call: Callable[[], _T]) -> _T:
        """``call()``, retried while every live session is busy (``CapacityError``: wait for a slot)."""
        while True:
            try:
                return call()
            except CapacityError as e:
                log.info("upload operation %s: %s", op_id, e)
                deadline = self.clock() + self.capacity_retry_s
                while self.clock() < deadline:
                    self._check(op_id)
                    time.sleep(min(self.poll_s, self.capacity_retry_s))

    def _put(self, op_id: str, sid: str, seq: int, t_ns: int, parts: Mapping[str, bytes]) -> PutResult:
        try:
            return self._while_full(op_id, lambda: self.sessions.put_frame(sid, seq, t_ns, parts))
        except NotFoundError:  # the manager's SessionDeletedError, or the rows already gone
            raise _SessionDeleted from None
        except (SessionError, StoreError) as e:
            raise UploadError(ABORTED, f"frame {seq}: {e}") from None

    def _wait(self, job: UploadJob, sid: str, seq: int) -> None:
        """Wait until the worker processed every frame up to ``seq``, updating progress, checking cancel."""
        while True:
            self._check(job.id)
            try:
                status = self.sessions.wait_processed(sid, seq, timeout=self.poll_s)
            except EngineTimeout:
                self._progress(job, sid)
                continue
            except NotFoundError:
                raise _SessionDeleted from None
            except (SessionError, EngineError) as e:
                if self._deleted(sid):  # its worker was stopped by the deletion, under our feet
                    raise _SessionDeleted from None
                raise UploadError(ABORTED, f"the session's worker failed: {e}") from None
            job.processed(status.frames_processed)
            self._update(job)
            return

    def _deleted(self, sid: str) -> bool:
        """Whether the session was deleted (the manager refuses to reopen it, or its row is gone)."""
        try:
            self.sessions.status(sid)
        except NotFoundError:
            return True
        except Exception:  # any other failure is the caller's to report
            return False
        return False

    def _progress(self, job: UploadJob, sid: str) -> None:
        try:
            job.processed(self.sessions.status(sid).frames_processed)
        except NotFoundError:
            raise _SessionDeleted from None
        except (SessionError, EngineError) as e:
            log.warning("upload operation %s: no status from the worker: %s", job.id, e)
            return
        self._update(job)

    # --- store updates ---------------------------------------------------------------------------------

    def _check(self, op_id: str) -> None:
        if self._stop.is_set():
            raise _Stopped
        if self.store.get_operation(op_id, owner=ANY_OWNER).cancel_requested:
            raise _Cancelled

    def _update(
        self,
        job: UploadJob,
        *,
        stage: Stage | None = None,
        state: Literal["running"] | None = None,
        session_id: str | None = None,
        force: bool = False,
    ) -> None:
        """Write the metadata (at most every ``poll_s`` unless the stage changes or ``force``)."""
        now = self.clock()
        if stage is not None and stage != job.metadata.get("stage"):
            job.metadata["stage"] = stage
            force = True
        if not force and state is None and now - job.last_write < self.poll_s:
            return
        self.store.update_operation(job.id, state=state, metadata=job.metadata, session_id=session_id)
        job.last_write = now

    def _finish(
        self,
        job: UploadJob,
        state: Literal["succeeded", "failed", "cancelled"],
        *,
        response: dict[str, Any] | None = None,
        error: dict[str, Any] | None = None,
        close_session: str | None = None,
    ) -> None:
        """End the operation; ``close_session`` is closed in the same transaction (a crash leaves both
        done or neither), so that no later frame changes the result the operation reported."""
        with self.store.write():
            self.store.update_operation(job.id, metadata=job.metadata)
            if close_session is not None:
                try:
                    self.store.set_session_state(close_session, "closed", owner=ANY_OWNER)
                except NotFoundError:  # deleted after its last frame: nothing is left to report
                    raise _SessionDeleted from None
            self.store.finish_operation(job.id, state, response=response, error=error)
        self.folders.remove(job.id)
        log.info("upload operation %s %s", job.id, state)
