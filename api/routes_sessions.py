"""``/v1/sessions``: create, list, read and delete sessions (a key
sees only its own sessions).

Every route is scoped to the caller: the store is asked with ``owner=principal.owner_key_id``, so another
key's session is a 404, exactly like one that does not exist (its existence is not revealed). A session is
created ``open`` with its validated setup stored with defaults resolved; 201 carries ``Location``. The
setup's ``config`` is validated here against the pipeline's configuration tree
(``slam_service.config.PipelineConfig``, as the worker reads it), so a bad one is a 422 naming the field,
not a failure when the session opens; the body is read by ``api.json_body`` (a repeated key is a 422).
A session from a map (``map_id``, ``mode``) is checked against the map's setup here too
(``service.maps.map_mismatch``: a 422 on ``body.map_id`` naming what differs; another key's or an unknown
map a 404), and gets its copy of the map file before its row exists (``service.maps``).

The router is module-level; the routes take the app's state and the caller as dependencies
(``api.dependencies``).
"""

from __future__ import annotations

import asyncio
import uuid
from typing import Annotated, Any, Final

from fastapi import APIRouter, Depends, Path, Query, Request, Response
from pydantic import ValidationError

from api.dependencies import Caller, State, current_principal
from api.json_body import StrictJsonRoute
from api.problems import ApiError, problem_responses
from api.schemas import (
    ID_PATTERN,
    MAX_LISTED_REJECTED,
    RejectedFrame,
    Session,
    SessionCreate,
    SessionList,
    SessionListQuery,
    utc_from_ns,
)
from api.schemas.sessions import STORED_SETUP
from api.state import ServiceState
from slam_service.config import PipelineConfig
from slam_service.service import maps
from slam_service.service.engine_errors import START_MAP_REFUSED, EngineError
from slam_service.service.session_errors import SessionError
from slam_service.service.session_setup import SessionSetup
from slam_service.service.store import SessionRecord, Store

SessionId = Annotated[str, Path(pattern=ID_PATTERN, description="session id (from POST /v1/sessions)")]

_LOCATION_HEADER: Final = {
    "Location": {"description": "path of the new session, /v1/sessions/{id}", "schema": {"type": "string"}}
}


def session_location(session_id: str) -> str:
    return f"/v1/sessions/{session_id}"


def session_resource(record: SessionRecord, frames: int, store: Store | None = None) -> Session:
    """The API resource of a stored session (its setup is the validated body it was created with); with
    ``store``, its rejected frames (none for a new session)."""
    rejected = [] if store is None else store.rejected_frames(record.id, limit=MAX_LISTED_REJECTED)
    return Session(
        id=record.id,
        state=record.state,
        setup=SessionCreate.model_validate(record.setup, context={STORED_SETUP: True}),
        frames=frames,
        frames_rejected=0 if store is None or not rejected else store.rejected_frame_count(record.id),
        rejected_frames=[RejectedFrame(seq=r.seq, reason=r.reason) for r in rejected],
        created_at=utc_from_ns(record.created_ns),
        updated_at=utc_from_ns(record.updated_ns),
    )


def check_pixel_limit(body: SessionCreate, max_image_pixels: int) -> None:
    """422 when a camera's images would be over the server's pixel limit (no frame could be accepted)."""
    errors = [
        {
            "loc": ["body", "cameras", i],
            "msg": f"{cam.width}x{cam.height} = {cam.width * cam.height} pixels is over the server's image "
            f"pixel limit of {max_image_pixels}",
        }
        for i, cam in enumerate(body.cameras)
        if cam.width * cam.height > max_image_pixels
    ]
    if errors:
        raise ApiError.unprocessable(f"cameras[{errors[0]['loc'][2]}]: {errors[0]['msg']}", errors)


def check_config(body: SessionCreate) -> None:
    """422 naming each invalid field of the setup's ``config`` (the pipeline configuration tree, validated
    as the worker will validate it when the session opens)."""
    if body.config is None:
        return
    try:
        PipelineConfig.model_validate(body.config)
    except ValidationError as e:
        raise ApiError.from_validation_error(e, ("body", "config")) from None


def start_map(state: ServiceState, body: SessionCreate, setup: dict[str, Any], owner: str | None) -> bytes:
    """The bytes of the map the new session starts from, once it fits the session's setup: 404 for a map
    the caller does not own, 422 on ``body.map_id`` naming what differs."""
    assert body.map_id is not None
    slam_map, data = maps.load_start_map(state.frames, body.map_id, owner=owner)
    try:
        why = maps.map_mismatch(slam_map, SessionSetup.from_document(setup), body.config)
    except EngineError as e:
        why = str(e)
    if why is not None:
        detail = f"map_id: map {body.map_id!r} does not fit the session: {why}"
        raise ApiError.unprocessable(detail, [{"loc": ["body", "map_id"], "msg": detail}])
    return data


def require_json(request: Request) -> None:
    """415 unless the body is JSON (``application/json`` or ``application/*+json``)."""
    value = request.headers.get("content-type")
    media = None if value is None else value.split(";", 1)[0].strip().lower()
    if media is None or not (
        media == "application/json" or (media.startswith("application/") and media.endswith("+json"))
    ):
        raise ApiError.unsupported_media_type(media, ["application/json"])


def _read_session(store: Store, session_id: str, owner: str | None) -> Session:
    record = store.get_session(session_id, owner=owner)
    return session_resource(record, store.frame_count(session_id), store)


sessions_router = APIRouter(tags=["sessions"], responses=problem_responses(503), route_class=StrictJsonRoute)
"""The session routes (mounted under /v1)."""


@sessions_router.post(
    "/sessions",
    status_code=201,
    response_model=Session,
    summary="Create a live session with its sensor setup",
    responses={201: {"description": "Created", "headers": _LOCATION_HEADER}, **problem_responses(415)},
    dependencies=[Depends(current_principal), Depends(require_json)],  # 401 / 429 before 415
)
async def create_session(body: SessionCreate, response: Response, state: State, caller: Caller) -> Session:
    check_pixel_limit(body, state.settings.max_image_pixels)
    check_config(body)
    setup = body.model_dump(mode="json")

    def create() -> SessionRecord:
        if body.map_id is None:
            return state.store.create_session(body.sensor, setup, owner_key_id=caller.owner_key_id)
        data = start_map(state, body, setup, caller.owner_key_id)
        sid = uuid.uuid4().hex
        maps.store_start_map(state.frames, sid, data)  # a crash before the row: recovery removes it
        return state.store.create_session(
            body.sensor, setup, owner_key_id=caller.owner_key_id, session_id=sid
        )

    record = await asyncio.to_thread(create)
    try:
        await asyncio.to_thread(state.session_created, record)  # the session is deleted if it is refused
    except SessionError as e:
        if body.map_id is None or START_MAP_REFUSED not in str(e):
            raise
        # what only the worker checks (the vocabulary of the map's bags of words, the file's content)
        detail = f"map_id: map {body.map_id!r} does not fit the session: {e}"
        raise ApiError.unprocessable(detail, [{"loc": ["body", "map_id"], "msg": detail}]) from None
    response.headers["Location"] = session_location(record.id)
    return session_resource(record, 0)


@sessions_router.get("/sessions", response_model=SessionList, summary="The caller's sessions, oldest first")
async def list_sessions(
    query: Annotated[SessionListQuery, Query()], state: State, caller: Caller
) -> SessionList:
    def read() -> SessionList:
        store = state.store
        records = store.list_sessions(owner=caller.owner_key_id, state=query.state, limit=query.limit)
        return SessionList(sessions=[session_resource(r, store.frame_count(r.id), store) for r in records])

    return await asyncio.to_thread(read)


@sessions_router.get(
    "/sessions/{session_id}",
    response_model=Session,
    summary="One session",
    responses=problem_responses(404),
)
async def get_session(session_id: SessionId, state: State, caller: Caller) -> Session:
    return await asyncio.to_thread(_read_session, state.store, session_id, caller.owner_key_id)


@sessions_router.delete(
    "/sessions/{session_id}",
    status_code=204,
    response_class=Response,
    summary="Delete a session with its frames, samples and snapshots",
    responses={204: {"description": "Deleted"}, **problem_responses(404)},
)
async def delete_session(session_id: SessionId, state: State, caller: Caller) -> Response:
    def delete() -> None:
        state.store.get_session(session_id, owner=caller.owner_key_id)  # 404 before telling anyone
        state.session_deleted(session_id)
        state.frames.delete_session(session_id, owner=caller.owner_key_id)

    await asyncio.to_thread(delete)
    return Response(status_code=204)
