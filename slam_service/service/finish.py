"""Finishing a live session (``POST /v1/sessions/{id}:finish``): a long-running operation of kind
``finish`` that the upload operations' runner (``operations.OperationRunner``) runs beside its uploads
(DESIGN.md, "Process model": the adjustment runs in the session's worker, never in the API process).

- The request (:func:`request_finish`) closes the session and creates the operation in one transaction: from
  then on frames and samples are refused (409, "session ... is closed"), so the final result covers
  exactly the frames stored before it. Asked again, the session's operation is answered (idempotent), unless
  it failed or was cancelled: then a new one is made. A ``failed`` session, or one an upload is still
  filling, cannot be finished (``ConflictError``, 409).
- The job (:func:`run_finish`): ``SessionManager.finish`` runs ``SlamPipeline.final_bundle_adjustment`` in
  the session's worker after every stored frame, as ``slam-service run --final-ba`` does after its last
  one (none with fewer than 2 keyframes: the response's ``note`` says so); the results before and after
  it are stored (``stage_files``); a ``finished`` event goes to the session's event log; the worker, whose
  map the adjustment moved, is evicted, so a later read it serves (pose, covariances) replays the online
  state; then the operation succeeds with the adjustment's report.
- Crash safety: a worker killed during the adjustment is restarted from its snapshot and the replay of its
  frames and asked again (``SessionManager.finish``; the replay is bit-identical, so is the result). An API
  process killed meanwhile leaves the operation unfinished: the runner resumes it at the next start
  (``OperationRunner.start``) and runs the adjustment again on the same frames.

Imports neither gtsam nor OpenCV (the API process imports it).
"""

from __future__ import annotations

import logging
import threading
from typing import Any, Final, Literal, Protocol, runtime_checkable

from slam_service.service.engine import EngineError, EngineTimeout, FinishedEvent, FinishResult
from slam_service.service.event_log import EventLog
from slam_service.service.files import FrameStore
from slam_service.service.session_errors import ServiceStoppingError, SessionError, SessionFailedError
from slam_service.service.stage_files import write_stages
from slam_service.service.store import (
    ANY_OWNER,
    ConflictError,
    NotFoundError,
    OperationRecord,
    OwnerFilter,
    Store,
)
from slam_service.service.upload_errors import ABORTED, CANCELLED, DEADLINE_EXCEEDED, INTERNAL
from slam_service.service.upload_staging import KIND as UPLOAD_KIND

log = logging.getLogger(__name__)

FINISH_KIND: Final = "finish"
FINISH_TIMEOUT_S: Final = 6 * 3600.0  # the final adjustment of a long session takes minutes, not hours


@runtime_checkable
class FinishSessions(Protocol):
    """What the finish job needs of the session manager (``sessions.SessionManager`` has it)."""

    def finish(self, session_id: str, timeout: float = ...) -> FinishResult: ...

    def events(self, session_id: str) -> EventLog: ...

    def evict(self, session_id: str) -> bool: ...


class FinishStopped(Exception):
    """The service stops during the finish: the operation stays unfinished and resumes at the next start."""


def request_finish(store: Store, session_id: str, *, owner: OwnerFilter) -> tuple[OperationRecord, bool]:
    """The session's finish operation, created (and the session closed) in one transaction; ``(operation,
    created)`` (module docstring). ``NotFoundError`` for a session the owner does not see."""
    with store.write():
        record = store.get_session(session_id, owner=owner)
        existing = store.session_operation(session_id, FINISH_KIND)
        if existing is not None and existing.state not in ("failed", "cancelled"):
            return existing, False
        if record.state == "failed":
            raise ConflictError(
                f"session {session_id!r} failed (its worker kept dying): it cannot be finished"
            )
        upload = store.session_operation(session_id, UPLOAD_KIND)
        if upload is not None and not upload.done:
            raise ConflictError(
                f"session {session_id!r} is being filled by upload operation {upload.id!r}: finish it once "
                "the upload is done"
            )
        if record.state == "open":
            store.set_session_state(session_id, "closed", owner=ANY_OWNER)
        metadata = {"stage": "queued", "sensor": record.sensor, "frames_total": store.frame_count(session_id)}
        op, _ = store.create_operation(
            FINISH_KIND, metadata, owner_key_id=record.owner_key_id, session_id=session_id
        )
    log.info("session %s: finish operation %s created; the session is closed", session_id, op.id)
    return op, True


def finish_response(session_id: str, result: FinishResult) -> dict[str, Any]:
    """The operation's response: the session, what the worker processed, the adjustment's report."""
    return {
        "session_id": session_id,
        "frames": result.frames_processed,
        "keyframes": result.keyframes,
        "final_ba": result.bundle_adjustment,
        "note": result.note,
    }


def run_finish(
    op: OperationRecord,
    frames: FrameStore,
    sessions: FinishSessions,
    stopping: threading.Event,
    timeout_s: float = FINISH_TIMEOUT_S,
) -> None:
    """Run finish operation ``op`` to its end (module docstring); :class:`FinishStopped` when the service
    stops first (the operation stays unfinished)."""
    store = frames.store
    sid = op.session_id
    metadata = dict(op.metadata)
    try:
        if sid is None:  # the row's session_id is cleared when its session is deleted
            raise NotFoundError(f"operation {op.id!r}: its session was deleted")
        metadata.update(stage="optimizing", frames_total=store.frame_count(sid))
        store.update_operation(op.id, state="running", metadata=metadata)
        result = sessions.finish(sid, timeout_s)
        metadata["stage"] = "exporting"
        store.update_operation(op.id, metadata=metadata)
        write_stages(frames.data_dir.exports_dir(sid), result)
        _announce(sessions, sid, op.id, result)
        metadata.update(stage="finished", frames_done=result.frames_processed)
        with store.write():
            store.get_session(sid, owner=ANY_OWNER)  # deleted meanwhile: nothing is left to report
            store.update_operation(op.id, metadata=metadata)
            store.finish_operation(op.id, "succeeded", response=finish_response(sid, result))
    except NotFoundError:  # the manager's SessionDeletedError, or the rows already gone
        message = f"cancelled: session {sid!r} was deleted while it was being finished"
        _end(store, op.id, metadata, "cancelled", CANCELLED, message)
        return
    except SessionFailedError as e:
        _end(store, op.id, metadata, "failed", ABORTED, str(e))
        return
    except (SessionError, EngineError) as e:
        if stopping.is_set() or isinstance(e, ServiceStoppingError):
            raise FinishStopped(str(e)) from None
        code = DEADLINE_EXCEEDED if isinstance(e, EngineTimeout) else INTERNAL
        _end(store, op.id, metadata, "failed", code, f"session {sid!r} could not be finished: {e}")
        return
    except Exception as e:  # e.g. the disk full when storing the stages: fail it, the runner goes on
        if stopping.is_set():  # the store closing under us at shutdown: resume at the next start
            raise FinishStopped(f"{type(e).__name__}: {e}") from None
        log.exception("finish operation %s: unexpected error", op.id)
        _end(store, op.id, metadata, "failed", INTERNAL, f"{type(e).__name__}: {e}")
        return
    log.info("session %s finished (operation %s)", sid, op.id)


def _announce(sessions: FinishSessions, sid: str, op_id: str, result: FinishResult) -> None:
    """Once the results are stored, before the operation is done (a client that sees it done finds both):
    the ``finished`` event, then the worker's eviction (its map is the adjusted one; module docstring)."""
    events = sessions.events(sid)
    events.append(
        FinishedEvent(
            events.last_id + 1,
            op_id,
            result.frames_processed,
            result.keyframes,
            result.bundle_adjustment is not None,
            result.note,
        )
    )
    try:
        sessions.evict(sid)
    except Exception:  # the results are stored; the worker goes when idle (its reads: the adjusted map)
        log.exception("session %s: evicting the finished worker failed", sid)


def _end(
    store: Store,
    op_id: str,
    metadata: dict[str, Any],
    state: Literal["failed", "cancelled"],
    code: int,
    message: str,
) -> None:
    """End the operation ``state`` with a google.rpc ``code`` and ``message``."""
    log.warning("finish operation %s %s: %s", op_id, state, message)
    try:
        store.update_operation(op_id, metadata=metadata)
        store.finish_operation(op_id, state, error={"code": code, "message": message})
    except NotFoundError:  # the session and its operation rows went with the deletion
        pass
