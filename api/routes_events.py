"""``GET /v1/sessions/{id}/events``: Server-Sent Events mapped 1:1 from the engine's (``engine.Event``) with
the same ids, so a client resumes with ``Last-Event-ID``. See :func:`sse_message` for what
each carries and what is left out, and :class:`EventStreamOptions` for the loop (no thread per subscriber,
bounded memory). The route is part of ``routes_results.results_router``.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Annotated, Final

import numpy as np
from fastapi import APIRouter, Depends, FastAPI, Header, Request
from fastapi.responses import Response, StreamingResponse

from api.app import V1_PROBLEMS
from api.dependencies import Caller, State
from api.engine_calls import ResultSource, call, session, source
from api.problems import ApiError, problem_content
from api.routes_sessions import SessionId
from api.schemas import (
    Event,
    FinishedEvent,
    FrameErrorEvent,
    KeyframeEvent,
    LoopEvent,
    PoseEvent,
    SamplesEvent,
    SessionEvent,
    TrackingEvent,
    ns_to_seconds,
)
from api.state import ServiceState
from slam_service.service.engine import Event as EngineEvent
from slam_service.service.engine import FinishedEvent as EngineFinishedEvent
from slam_service.service.engine import FrameErrorEvent as EngineFrameErrorEvent
from slam_service.service.engine import KeyframeEvent as EngineKeyframeEvent
from slam_service.service.engine import LoopEvent as EngineLoopEvent
from slam_service.service.engine import PoseEvent as EnginePoseEvent
from slam_service.service.engine import SamplesEvent as EngineSamplesEvent
from slam_service.service.engine import TrackingEvent as EngineTrackingEvent
from slam_service.service.event_log import EventLog
from slam_service.service.finish import FINISH_KIND
from slam_service.service.store import ANY_OWNER, NotFoundError, SessionRecord

log = logging.getLogger("api.routes_events")

MAX_EVENT_ID: Final = 2**63 - 1
EVENT_STREAM: Final = "text/event-stream"
RETRY_MS: Final = 2000  # the SSE `retry:` a client waits before reconnecting
_EVENT_MODELS: Final = (
    PoseEvent,
    KeyframeEvent,
    TrackingEvent,
    FrameErrorEvent,
    SamplesEvent,
    LoopEvent,
    FinishedEvent,
    SessionEvent,
)


@dataclass(frozen=True)
class EventStreamOptions:
    """How an event stream runs. It polls its session's ``EventLog`` from the event loop every ``poll_s`` (a
    lock and a read: no thread per subscriber), takes at most ``batch`` events at a time and sends them one
    by one, each ``await send`` waiting for the client (so a subscriber holds at most ``batch`` events plus
    the transport's buffer); sends a ``: keep-alive`` comment after ``keepalive_s`` of silence; and every
    ``check_s`` looks the session up: deleted, ``closed`` or ``failed``, a last ``session`` event ends the
    stream. Once ``stopping`` is set (None: ``ServiceState.stopping``, which the server of
    ``slam_service.service.server`` sets when its shutdown begins, before uvicorn waits for open
    responses to finish), or the hooks are closed, a stream ends cleanly without one (the client resumes
    later). Otherwise uvicorn cancels an open stream at its graceful-shutdown timeout
    (``server.GRACEFUL_SHUTDOWN_S``): the client sees a truncated body; nothing is left running either way."""

    poll_s: float = 0.05
    keepalive_s: float = 15.0
    check_s: float = 1.0
    batch: int = 256
    stopping: threading.Event | None = None

    def __post_init__(self) -> None:
        if not (self.poll_s > 0 and self.keepalive_s > 0 and self.check_s > 0 and self.batch >= 1):
            raise ValueError(
                f"poll_s, keepalive_s and check_s must be > 0 and batch >= 1, got {self.poll_s}, "
                f"{self.keepalive_s}, {self.check_s}, {self.batch}"
            )


def configure_event_streams(app: FastAPI, options: EventStreamOptions) -> None:
    """Set how the event streams of ``app`` run (the defaults otherwise)."""
    app.state.event_stream_options = options


def event_stream_options(request: Request) -> EventStreamOptions:
    options: EventStreamOptions = getattr(request.app.state, "event_stream_options", EventStreamOptions())
    return options


def sse_message(ev: EngineEvent) -> str | None:
    """The SSE message (``id:``, ``event:``, one ``data:`` line of JSON) of an engine event, or None when
    ``api.schemas.Event`` has no form for it.

    - pose -> ``PoseEvent`` (a frame lost before any map exists has no pose: not sent; ``reason`` and
      ``num_inliers`` have no field);
    - keyframe -> ``KeyframeEvent`` of the new keyframe with its pose after the backend's update. The
      engine's corrections of earlier keyframes (in the same event) have no id of their own: re-read
      ``trajectory?keyframes=true``. ``landmarks``: those the keyframe observed when it was made;
    - tracking -> ``TrackingEvent``; frame_error -> ``FrameErrorEvent`` (the engine's message is its
      ``reason``): an acknowledged frame the worker could not process;
    - samples -> ``SamplesEvent``: late samples (stored after a later frame was tracked) and what the
      pipeline did with them;
    - loop -> ``LoopEvent``: a loop closed, the map corrected;
    - finished -> ``FinishedEvent``: the finish operation stored the final results."""
    model: (
        PoseEvent | KeyframeEvent | TrackingEvent | FrameErrorEvent | SamplesEvent | LoopEvent | FinishedEvent
    )
    if isinstance(ev, EnginePoseEvent):
        if ev.T_w_c is None:
            return None
        model = PoseEvent(
            id=ev.id,
            seq=ev.seq,
            t=ns_to_seconds(ev.t_ns),
            tracking=ev.state,
            T_w_c=ev.T_w_c.tolist(),
            imu_covered=ev.imu_covered,
        )
    elif isinstance(ev, EngineKeyframeEvent):
        mine = np.flatnonzero(np.asarray(ev.updated_kf_ids) == ev.kf_id)
        if mine.size == 0:
            log.warning("keyframe event %d: keyframe %d is not among its updates; not sent", ev.id, ev.kf_id)
            return None
        model = KeyframeEvent(
            id=ev.id,
            kf_id=ev.kf_id,
            seq=ev.seq,
            t=ns_to_seconds(ev.t_ns),
            T_w_c=np.asarray(ev.updated_T_w_c[int(mine[0])]).tolist(),
            landmarks=ev.landmarks,
        )
    elif isinstance(ev, EngineTrackingEvent):
        model = TrackingEvent(id=ev.id, state=ev.state, reason=ev.reason or None, seq=ev.seq)
    elif isinstance(ev, EngineFrameErrorEvent):
        model = FrameErrorEvent(id=ev.id, seq=ev.seq, reason=ev.message)
    elif isinstance(ev, EngineSamplesEvent):
        model = SamplesEvent(
            id=ev.id, seq=ev.seq, stream=ev.stream, late=ev.late, dropped=ev.dropped, reason=ev.message
        )
    elif isinstance(ev, EngineLoopEvent):
        model = LoopEvent(
            id=ev.id,
            seq=ev.seq,
            t=ns_to_seconds(ev.t_ns),
            kf_id=ev.kf_id,
            loop_kf_id=ev.loop_kf_id,
            loop_t=ns_to_seconds(ev.loop_t_ns),
            inliers=ev.inliers,
            fused=ev.fused,
            correction_m=ev.correction_m,
            correction_deg=ev.correction_deg,
        )
    elif isinstance(ev, EngineFinishedEvent):
        model = FinishedEvent(
            id=ev.id,
            operation_id=ev.operation_id,
            frames=ev.frames_processed,
            keyframes=ev.keyframes,
            bundle_adjustment=ev.bundle_adjustment,
            note=ev.note,
        )
    else:
        return None
    # a session that fuses no IMU sends the pose events it always did (no imu_covered member)
    visual = isinstance(model, PoseEvent) and model.imu_covered is None
    return _frame(model.id, model.type, model.model_dump_json(exclude={"imu_covered"} if visual else None))


def _frame(event_id: int, kind: str, data: str) -> str:
    return f"id: {event_id}\nevent: {kind}\ndata: {data}\n\n"


class EventStreamResponse(StreamingResponse):
    """``text/event-stream``; named so that the OpenAPI document lists the events under that type."""

    media_type = EVENT_STREAM


_EVENT_DATA_SCHEMA: Final = {
    "oneOf": [{"$ref": f"#/components/schemas/{m.__name__}"} for m in _EVENT_MODELS],
    "discriminator": {
        "propertyName": "type",
        "mapping": {
            m.model_fields["type"].default: f"#/components/schemas/{m.__name__}" for m in _EVENT_MODELS
        },
    },
}


events_router = APIRouter()
"""The event route (``routes_results.results_router`` includes it, with its tag)."""


@events_router.get(
    "/sessions/{session_id}/events",
    response_model=Event,  # puts the event models into the components; the body is the stream below
    response_class=EventStreamResponse,
    summary="Server-Sent Events: poses, keyframes, tracking state, frame errors; resume with Last-Event-ID",
    description=(
        "Each message has `id:` (the event id), `event:` (its type) and one `data:` line, the JSON of "
        "the event (`x-event-data`). Without Last-Event-ID the stream starts at the oldest event the "
        "service holds; with it, after that id (410 when events after it were dropped). `: keep-alive` "
        "comments come after 15 s of silence. The stream ends after a `session` event (deleted, closed, "
        "failed; a session being finished sends `finished` first, once its final results are stored), or when the service stops (reconnect and resume). A `frame_error` names an "
        "acknowledged frame the worker could not process (`seq`, `reason`); a `samples` event, samples stored "
        "after a later frame was tracked (`late`, of which `dropped` could not be used). A `pose` of a "
        "session that fuses the IMU says whether IMU covered its frame (`imu_covered`). Not sent: poses of frames lost "
        "before any map exists, and the engine's corrections of earlier keyframes (re-read "
        "trajectory?keyframes=true); keyframe `landmarks`: those the keyframe observed when it was made."
    ),
    responses={
        200: {
            "description": "the event stream",
            "content": {
                EVENT_STREAM: {
                    "schema": {"type": "string", "description": "text/event-stream messages"},
                    "x-event-data": _EVENT_DATA_SCHEMA,
                }
            },
        },
        **problem_content(*V1_PROBLEMS, 404, 409, 410, 503),
    },
)
async def get_events(
    session_id: SessionId,
    state: State,
    caller: Caller,
    options: Annotated[EventStreamOptions, Depends(event_stream_options)],
    last_event_id: Annotated[
        int | None,
        Header(
            alias="Last-Event-ID",
            ge=0,
            le=MAX_EVENT_ID,
            description="the id of the last event received: the stream resumes after it",
        ),
    ] = None,
) -> Response:
    await session(state, session_id, caller)
    src = source(state)
    await call(session_id, src.open, session_id)  # restores an evicted session: its events come back
    events = src.events(session_id)
    first = events.first_id
    if last_event_id is not None and first is not None and last_event_id + 1 < first:
        raise ApiError(
            410,
            f"session {session_id!r}: events {last_event_id + 1} to {first - 1} are no longer held (the "
            f"service keeps the latest events, from id {first}); reload the trajectory and the map, "
            "then reconnect without Last-Event-ID",
            type_slug="events-expired",
        )
    start = last_event_id if last_event_id is not None else (first - 1 if first is not None else 0)
    return EventStreamResponse(
        stream(state, options, session_id, src, events, start),
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )


async def stream(
    state: ServiceState,
    options: EventStreamOptions,
    session_id: str,
    src: ResultSource,
    events: EventLog,
    cursor: int,
) -> AsyncIterator[str]:
    """The SSE body from after event ``cursor`` (:class:`EventStreamOptions` says how it runs and ends)."""
    stopping = options.stopping if options.stopping is not None else state.stopping
    loop = asyncio.get_running_loop()
    yield f"retry: {RETRY_MS}\n\n"
    last_sent = last_check = loop.time()
    while True:
        if stopping.is_set():
            yield ": the service is stopping; reconnect with Last-Event-ID to resume\n\n"
            return
        got = events.after(cursor, limit=options.batch) if events.last_id > cursor else []
        if got:
            if got[0].id > cursor + 1:  # ids are consecutive: the log dropped some before we read them
                yield (
                    f": events {cursor + 1} to {got[0].id - 1} were dropped before they were sent; "
                    "reconnect with Last-Event-ID to be told how to catch up\n\n"
                )
                return
            for ev in got:
                cursor = ev.id
                message = sse_message(ev)
                if message is not None:
                    yield message
                    last_sent = loop.time()
            continue
        now = loop.time()
        if now - last_check >= options.check_s:
            last_check = now
            end = await ending(state, session_id, src, max(cursor, events.last_id) + 1)
            if end is not None:
                if end:
                    yield end
                return
        if now - last_sent >= options.keepalive_s:
            yield ": keep-alive\n\n"
            last_sent = now
        await asyncio.sleep(options.poll_s)


async def ending(state: ServiceState, session_id: str, src: ResultSource, event_id: int) -> str | None:
    """The last message of a stream whose session is gone, closed or failed ('' when the service stops
    without a word), or None to go on."""
    if state.hooks is not src:
        return ""
    try:
        record: SessionRecord = await asyncio.to_thread(state.store.get_session, session_id, owner=ANY_OWNER)
    except NotFoundError:
        ev = SessionEvent(id=event_id, state="closed", detail="the session was deleted")
        return _frame(ev.id, ev.type, ev.model_dump_json())
    except Exception as e:  # the store is closing with the service: end, the client resumes
        log.info("event stream of session %s ends: %s", session_id, e)
        return ""
    if record.state == "open":
        return None
    detail = "its worker kept dying; see the service log" if record.state == "failed" else None
    if record.state == "closed":  # a session being finished is closed: its stream waits for `finished`
        op = await asyncio.to_thread(state.store.session_operation, session_id, FINISH_KIND)
        if op is not None and not op.done:
            return None
        if op is not None and op.state == "succeeded":
            detail = f"finished by operation {op.id}: its final results are at stage=final"
    ev = SessionEvent(id=event_id, state=record.state, detail=detail)
    return _frame(ev.id, ev.type, ev.model_dump_json())
