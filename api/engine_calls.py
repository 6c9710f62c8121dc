"""How a result route reaches a session's engine (DESIGN.md, "Process model"): the session hooks as a
:class:`ResultSource` (503 while the service starts or stops, or when it runs no engine), the caller's
session (404 for another key's, as in ``routes_sessions``), a call in a worker thread with the session
manager's errors as problems, and :func:`settled`: 503 with ``Retry-After`` while a session's snapshot is
replaying (the replayed part would be served as if it were the whole).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any, Protocol, TypeVar, runtime_checkable

from api.problems import ApiError
from api.state import ServiceState
from slam_service.messages import Trajectory
from slam_service.service.engine import (
    EngineError,
    EngineInfo,
    EngineStatus,
    Estimate,
    KeyframeMap,
    MapPoints,
    PoseCovariances,
)
from slam_service.service.event_log import EventLog
from slam_service.service.keys import Principal
from slam_service.service.session_errors import CapacityError, SessionError, SessionFailedError
from slam_service.service.store import SessionRecord

_T = TypeVar("_T")


@runtime_checkable
class ResultSource(Protocol):
    """What the routes read from the session hooks (``sessions.SessionManager`` has it); calls block."""

    def open(self, session_id: str) -> EngineInfo: ...

    def status(self, session_id: str) -> EngineStatus: ...

    def estimate(self, session_id: str) -> Estimate: ...

    def trajectory(self, session_id: str, *, keyframes: bool = False) -> Trajectory: ...

    def landmarks(self, session_id: str) -> MapPoints: ...

    def keyframe_map(self, session_id: str) -> KeyframeMap: ...

    def keyframe_covariances(self, session_id: str) -> PoseCovariances: ...

    def events(self, session_id: str) -> EventLog: ...


def source(state: ServiceState) -> ResultSource:
    """The session hooks as a result source, else 503 (starting, stopping, or no engine at all)."""
    hooks = state.hooks
    if hooks is None:
        _ = state.store  # 503 "not started" while the service is starting or stopping
    if not isinstance(hooks, ResultSource):
        raise ApiError.unavailable("this service runs no session engine: nothing computes results")
    return hooks


async def session(state: ServiceState, session_id: str, caller: Principal) -> SessionRecord:
    """The caller's session (404 for another key's)."""
    record: SessionRecord = await asyncio.to_thread(
        state.store.get_session, session_id, owner=caller.owner_key_id
    )
    return record


async def call(session_id: str, fn: Callable[..., _T], *args: Any, **kw: Any) -> _T:
    """``fn(*args, **kw)`` in a thread; the manager's errors become problems."""
    try:
        return await asyncio.to_thread(fn, *args, **kw)
    except CapacityError as e:
        raise ApiError.unavailable(str(e), retry_after_s=5) from None
    except SessionFailedError as e:
        raise ApiError(409, str(e), type_slug="session-failed") from None
    except SessionError as e:
        raise ApiError(409, str(e), type_slug="session-cannot-run") from None
    except EngineError as e:
        raise ApiError.unavailable(
            f"session {session_id!r}: its engine did not answer: {e}", retry_after_s=1
        ) from None


async def settled(state: ServiceState, session_id: str) -> ResultSource:
    """The source, once the session's engine is not replaying a snapshot (else 503 Retry-After)."""
    src = source(state)
    status = await call(session_id, src.status, session_id)
    if status.restoring:
        raise ApiError.unavailable(
            f"session {session_id!r} is being restored: its frames up to seq {status.restored_upto_seq} "
            f"are replaying (at seq {status.last_processed_seq}); retry shortly",
            retry_after_s=2,
        )
    return src
