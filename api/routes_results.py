"""What a live session has computed: ``/v1/sessions/{id}/pose``, ``/trajectory``, ``/map``, ``/events``,
``/ground-truth`` and ``/metrics`` (issue 3, "API").

The data comes from the session manager plugged in as the service's hooks (``ServiceState.hooks``, a
``slam_service.service.sessions.SessionManager``): every call is an engine round trip or an fsync, so it
runs in a worker thread. A session being restored (its snapshot's frames replaying) answers 503 with
``Retry-After`` for trajectory, map and metrics: the replayed part would be served as if it were the whole.
Another key's session is a 404, as in ``routes_sessions``.

- pose: the engine's latest estimate. ``covariance`` is the tracker's covariance of that frame's pose
  (``engine.Estimate``), null for a lost frame or when the tracker gives none.
- trajectory: ``T_w_c`` of the left camera; tum / kitti / euroc are ``io.trajectory_io``'s writers, so the
  text is byte for byte what ``slam-service run`` writes (``trajectory.tum``, ``keyframes.tum``). KITTI
  text has no time (``format_kitti``). The engine gives keyframe poses without their ids: ``kf_id`` is null.
- map: landmarks in W. Colours are the RGB-D pipeline's (BGR in ``engine.MapPoints``, RGB here), null
  for the other sensors. ``colmap`` is a zip of the COLMAP text model (``io.colmap_model``, pycolmap,
  imported on the first such request: ~0.12 s and ~57 MB resident, measured 2026-12-14; writing releases
  the GIL) from one engine query (``engine.KeyframeMap``): the camera the pipeline measures in (the
  rectified left camera for stereo), the keyframes as images (``kf_<id>_<t_ns>.png``, as ``slam-service
  run`` names them) with their observations, and the landmarks with their tracks.
- events: Server-Sent Events mapped 1:1 from the engine's (``engine.Event``) with the same ids, so a
  client resumes with ``Last-Event-ID``. See :func:`sse_message` for what each carries and what is
  left out, and :func:`results_router` for the loop (no thread per subscriber, bounded memory).
- ground truth: a TUM file of ``T_w_c`` of the left camera (``io.trajectory_io.parse_tum``), stored as
  received under the session's ``exports/`` directory (``files.write_durable``: fsynced, atomic).
- metrics: ``eval.evaluate`` of the whole trajectory against it: SE(3) alignment, Sim(3) for monocular
  sensors (``align=auto``); 409 while there is no ground truth.

No ``from __future__ import annotations``: see ``routes_sessions``.
"""

import asyncio
import io
import json
import logging
import re
import tempfile
import threading
import zipfile
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Final, Literal, Protocol, TypeVar, runtime_checkable

import numpy as np
from fastapi import APIRouter, Depends, Header, Query, Request
from fastapi.responses import Response, StreamingResponse
from numpy.typing import NDArray

from api.app import V1_PROBLEMS
from api.problems import PROBLEM_JSON, ApiError, problem_responses, status_title
from api.routes_sessions import SessionId
from api.schemas import (
    Event,
    GroundTruthAck,
    KeyframeEvent,
    MapQuery,
    MapResponse,
    MetricsQuery,
    MetricsResponse,
    Pose,
    PoseEvent,
    Problem,
    SessionEvent,
    TrackingEvent,
    TrajectoryQuery,
    TrajectoryResponse,
    ns_to_seconds,
)
from slam_service.geometry.quaternion import quat_from_matrix
from slam_service.io.ply import format_ply
from slam_service.io.trajectory_io import (
    EUROC_HEADER,
    ROTATION_TOL,
    TUM_HEADER,
    TrajectoryFormatError,
    format_euroc,
    format_kitti,
    format_tum,
    parse_tum,
)
from slam_service.messages import Trajectory
from slam_service.service.engine import (
    EngineError,
    EngineInfo,
    EngineStatus,
    Estimate,
    KeyframeMap,
    MapPoints,
)
from slam_service.service.engine import Event as EngineEvent
from slam_service.service.engine import KeyframeEvent as EngineKeyframeEvent
from slam_service.service.engine import PoseEvent as EnginePoseEvent
from slam_service.service.engine import TrackingEvent as EngineTrackingEvent
from slam_service.service.files import write_durable
from slam_service.service.keys import Principal
from slam_service.service.sessions import CapacityError, EventLog, SessionError, SessionFailedError
from slam_service.service.store import ANY_OWNER, NotFoundError, SessionRecord

if TYPE_CHECKING:
    from api.service_app import ServiceState
    from slam_service.eval import AlignMethod

log = logging.getLogger("api.routes_results")

GROUND_TRUTH_FILE: Final = "ground_truth.tum"
GROUND_TRUTH_NAME: Final = "ground-truth"  # the "file" name parse errors cite: "ground-truth:LINE: ..."
MAX_DT_S: Final = 0.01  # association tolerance of /metrics, as `slam-service eval --max-dt`
MONO_SENSORS: Final = frozenset({"mono", "mono-inertial"})
MAX_EVENT_ID: Final = 2**63 - 1
EVENT_STREAM: Final = "text/event-stream"
GROUND_TRUTH_MEDIA: Final = ("text/plain", "application/octet-stream")
RETRY_MS: Final = 2000  # the SSE `retry:` a client waits before reconnecting
_LINE: Final = re.compile(rf"^{re.escape(GROUND_TRUTH_NAME)}:(\d+): ")
_ZIP_TIME: Final = (1980, 1, 1, 0, 0, 0)  # fixed member times: the same model gives the same zip bytes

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

    def events(self, session_id: str) -> EventLog: ...


# ------------------------------------------------------------------------------------------ encoders
def pose_resource(est: Estimate) -> Pose:
    """``GET .../pose`` of an engine estimate (``covariance`` null until the engine has one)."""
    return Pose(
        session_id=est.session_id,
        tracking=est.state,
        reason=est.reason or None,
        seq=est.seq,
        t=None if est.t_ns is None else ns_to_seconds(est.t_ns),
        t_ns=est.t_ns,
        T_w_c=None if est.T_w_c is None else np.asarray(est.T_w_c).tolist(),
        covariance=None if est.covariance is None else np.asarray(est.covariance).tolist(),
    )


def trajectory_json(session_id: str, traj: Trajectory, keyframes: bool) -> dict[str, Any]:
    """The ``TrajectoryResponse`` document (plain dicts: a long trajectory is not validated pose by pose;
    the tests validate it against the schema). Quaternions as ``format_tum`` computes them, (w, x, y, z)."""
    if len(traj) == 0:
        return {"session_id": session_id, "keyframes": keyframes, "poses": []}
    q = quat_from_matrix(traj.poses[:, :3, :3], tol=ROTATION_TOL)
    poses = [
        {"t": ns_to_seconds(ns), "t_ns": ns, "position": p, "quaternion": qq, "kf_id": None}
        for ns, p, qq in zip(traj.t_ns.tolist(), traj.poses[:, :3, 3].tolist(), q.tolist(), strict=True)
    ]
    return {"session_id": session_id, "keyframes": keyframes, "poses": poses}


def trajectory_text(traj: Trajectory, fmt: Literal["tum", "kitti", "euroc"], name: str) -> str:
    """TUM / KITTI / EuRoC text, as ``slam-service run`` writes it; a trajectory without poses yet is the
    format's header alone (the writers refuse an empty trajectory: no file is written offline then)."""
    if len(traj) == 0:
        return {"tum": TUM_HEADER + "\n", "kitti": "", "euroc": EUROC_HEADER + "\n"}[fmt]
    writer = {"tum": format_tum, "kitti": format_kitti, "euroc": format_euroc}[fmt]
    return writer(traj, name)


def rgb_of(points: MapPoints, sensor: str) -> NDArray[np.uint8] | None:
    """RGB colours (N, 3) of RGB-D landmarks (the pipeline samples BGR images), None for other sensors."""
    if sensor != "rgbd":
        return None
    return np.ascontiguousarray(np.asarray(points.colour, dtype=np.uint8).reshape(-1, 3)[:, ::-1])


def map_json(session_id: str, points: MapPoints, sensor: str, query: MapQuery) -> dict[str, Any]:
    """The ``MapResponse`` document: landmarks inside the (inclusive) box, the first ``limit`` by id."""
    ids = np.asarray(points.ids, dtype=np.int64).reshape(-1)
    p_w = np.asarray(points.p_w, dtype=np.float64).reshape(-1, 3)
    rgb = rgb_of(points, sensor)
    keep = np.ones(ids.shape[0], dtype=bool)
    box = query.box
    if box is not None:
        lo, hi = np.asarray(box[0]), np.asarray(box[1])
        keep = np.all((p_w >= lo) & (p_w <= hi), axis=1)
    inside = np.flatnonzero(keep)
    inside = inside[np.argsort(ids[inside], kind="stable")]
    shown = inside[: query.effective_limit]
    colours = [None] * shown.size if rgb is None else rgb[shown].tolist()
    return {
        "session_id": session_id,
        "total": int(inside.size),
        "truncated": bool(shown.size < inside.size),
        "points": [
            {"id": i, "xyz": xyz, "rgb": c}
            for i, xyz, c in zip(ids[shown].tolist(), p_w[shown].tolist(), colours, strict=True)
        ],
    }


def colmap_zip(record: SessionRecord, kmap: KeyframeMap) -> bytes:
    """A zip of the COLMAP text model at its root: cameras (the pipeline's: rectified left for stereo),
    images = keyframes (``kf_<id>_<t_ns>.png``, as ``slam-service run`` names them), points with their
    tracks (the keyframes' observations).

    pycolmap is imported here, on the first COLMAP request only (module docstring)."""
    from slam_service.io.colmap_model import ColmapModelError, keyframe_model, write_colmap_model

    points = kmap.points
    model = keyframe_model(
        [kmap.camera],
        kmap.T_w_c,
        np.asarray(points.p_w, dtype=np.float64).reshape(-1, 3),
        image_names=[
            f"kf_{k:06d}_{t}.png" for k, t in zip(kmap.kf_ids.tolist(), kmap.kf_t_ns.tolist(), strict=True)
        ],
        colors=rgb_of(points, record.sensor),
        obs_image=kmap.obs_image,
        obs_point=kmap.obs_point,
        obs_uv=kmap.obs_uv,
    )
    buf = io.BytesIO()
    with tempfile.TemporaryDirectory(prefix="slam-colmap-") as d:
        try:
            write_colmap_model(d, model, binary=False)
        except ColmapModelError as e:  # e.g. a camera with skew: COLMAP has none
            raise ApiError(
                409, f"session {record.id!r}: no COLMAP model: {e}", type_slug="not-representable"
            ) from None
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
            for f in sorted(Path(d).iterdir()):
                z.writestr(zipfile.ZipInfo(f.name, _ZIP_TIME), f.read_bytes(), zipfile.ZIP_DEFLATED)
    return buf.getvalue()


def sse_message(ev: EngineEvent) -> str | None:
    """The SSE message (``id:``, ``event:``, one ``data:`` line of JSON) of an engine event, or None when
    ``api.schemas.Event`` has no form for it.

    - pose -> ``PoseEvent`` (a frame lost before any map exists has no pose: not sent; ``reason`` and
      ``num_inliers`` have no field);
    - keyframe -> ``KeyframeEvent`` of the new keyframe with its pose after the backend's update. The
      engine's corrections of earlier keyframes (in the same event) have no id of their own: re-read
      ``trajectory?keyframes=true``. ``landmarks``: those the keyframe observed when it was made;
    - tracking -> ``TrackingEvent``; frame_error -> not sent (no schema type; the frame is skipped)."""
    model: PoseEvent | KeyframeEvent | TrackingEvent
    if isinstance(ev, EnginePoseEvent):
        if ev.T_w_c is None:
            return None
        model = PoseEvent(
            id=ev.id, seq=ev.seq, t=ns_to_seconds(ev.t_ns), tracking=ev.state, T_w_c=ev.T_w_c.tolist()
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
    else:
        return None
    return _frame(model.id, model.type, model.model_dump_json())


def _frame(event_id: int, kind: str, data: str) -> str:
    return f"id: {event_id}\nevent: {kind}\ndata: {data}\n\n"


# ----------------------------------------------------------------------------------- ground truth
def parse_ground_truth(body: bytes) -> Trajectory:
    """A TUM body -> Trajectory; a 422 names the line (``loc`` = ["body", "line N"]) or the body."""
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError as e:
        line = body[: e.start].count(b"\n") + 1
        msg = f"{GROUND_TRUTH_NAME}:{line}: byte 0x{body[e.start]:02x} at offset {e.start} is not UTF-8 text"
        raise ApiError.unprocessable(msg, [{"loc": ["body", f"line {line}"], "msg": msg}]) from None
    try:
        return parse_tum(text, GROUND_TRUTH_NAME)
    except TrajectoryFormatError as e:
        msg = str(e)
        m = _LINE.match(msg)
        loc = ["body", f"line {m.group(1)}"] if m else ["body"]
        raise ApiError.unprocessable(msg, [{"loc": loc, "msg": msg}]) from None


def metrics_document(
    session_id: str, est: Trajectory, gt: Trajectory, align: "AlignMethod", query: MetricsQuery
) -> dict[str, Any]:
    """``eval.evaluate`` as a ``MetricsResponse`` document; what cannot be evaluated is a 409.

    ``slam_service.eval`` (matplotlib for its plots: ~0.5 s, ~29 MB) is imported on the first request."""
    from slam_service.eval import AlignmentError, AssociationError, MetricsError, evaluate

    if len(est) == 0:
        raise ApiError(
            409, f"session {session_id!r} has no tracked pose yet", type_slug="nothing-to-evaluate"
        )
    try:
        report = evaluate(
            est,
            gt,
            align=align,
            max_dt_s=MAX_DT_S,
            rpe_delta=query.rpe_delta,
            rpe_unit=query.rpe_unit,
        )
    except (AssociationError, AlignmentError, MetricsError) as e:
        raise ApiError(
            409,
            f"session {session_id!r}: the trajectory cannot be evaluated against the ground truth: {e}",
            type_slug="nothing-to-evaluate",
        ) from None
    doc = report.to_dict()
    doc.pop("plot", None)
    doc["session_id"] = session_id
    return doc


# -------------------------------------------------------------------------------------- the router
_TRAJECTORY_FILES: Final = {"tum": "tum", "kitti": "kitti.txt", "euroc": "csv"}
_TEXT_MEDIA: Final = {"tum": "text/plain", "kitti": "text/plain", "euroc": "text/csv"}
PLY_MEDIA: Final = "application/octet-stream"
ZIP_MEDIA: Final = "application/zip"
_EVENT_MODELS: Final = (PoseEvent, KeyframeEvent, TrackingEvent, SessionEvent)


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


def _problem_content(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """Problem responses documented as application/problem+json explicitly: FastAPI would list a
    ``model`` response under the route's media type, text/event-stream here."""
    ref = {"$ref": f"#/components/schemas/{Problem.__name__}"}
    return {
        s: {"description": status_title(s), "content": {PROBLEM_JSON: {"schema": ref}}}
        for s in sorted(set(statuses))
    }


def _attachment(name: str) -> dict[str, str]:
    return {"Content-Disposition": f'attachment; filename="{name}"'}


def results_router(
    state: "ServiceState",
    *,
    poll_s: float = 0.05,
    keepalive_s: float = 15.0,
    check_s: float = 1.0,
    batch: int = 256,
    stopping: threading.Event | None = None,
) -> APIRouter:
    """The result routes over ``state``'s hooks (mounted under /v1).

    An event stream polls its session's ``EventLog`` from the event loop every ``poll_s`` (a lock and a
    read: no thread per subscriber), takes at most ``batch`` events at a time and sends them one by one,
    each ``await send`` waiting for the client (so a subscriber holds at most ``batch`` events plus the
    transport's buffer); sends a ``: keep-alive`` comment after ``keepalive_s`` of silence; and every
    ``check_s`` looks the session up: deleted, ``closed`` or ``failed``, a last ``session`` event ends the
    stream. Once ``stopping`` is set (default: ``state.stopping``, which the server of
    ``slam_service.service.server`` sets when its shutdown begins, before uvicorn waits for open
    responses to finish), or the hooks are closed, a stream ends cleanly without one (the client
    resumes later).
    Otherwise uvicorn cancels an open stream at its graceful-shutdown timeout
    (``server.GRACEFUL_SHUTDOWN_S``): the client sees a truncated body; nothing is left running either way."""
    if not (poll_s > 0 and keepalive_s > 0 and check_s > 0 and batch >= 1):
        raise ValueError(
            f"poll_s, keepalive_s and check_s must be > 0 and batch >= 1, got {poll_s}, {keepalive_s}, "
            f"{check_s}, {batch}"
        )
    router = APIRouter(tags=["results"], responses=problem_responses(404, 503))
    Caller = Annotated[Principal, Depends(state.principal)]
    if stopping is None:
        stopping = state.stopping

    def source() -> ResultSource:
        hooks = state.hooks
        if hooks is None:
            _ = state.store  # 503 "not started" while the service is starting or stopping
        if not isinstance(hooks, ResultSource):
            raise ApiError.unavailable("this service runs no session engine: nothing computes results")
        return hooks

    async def session(session_id: str, caller: Principal) -> SessionRecord:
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

    async def settled(session_id: str) -> ResultSource:
        """The source, once the session's engine is not replaying a snapshot (else 503 Retry-After)."""
        src = source()
        status = await call(session_id, src.status, session_id)
        if status.restoring:
            raise ApiError.unavailable(
                f"session {session_id!r} is being restored: its frames up to seq {status.restored_upto_seq} "
                f"are replaying (at seq {status.last_processed_seq}); retry shortly",
                retry_after_s=2,
            )
        return src

    # -- pose, trajectory ------------------------------------------------------------------------------

    @router.get(
        "/sessions/{session_id}/pose",
        response_model=Pose,
        summary="The latest pose estimate of the left camera with its tracking state",
        description=(
            "`covariance`: the tracker's 6x6 covariance of the pose (rx ry rz tx ty tz, right perturbation "
            "as gtsam's Pose3), null for a lost frame or when the tracker gives none."
        ),
        responses=problem_responses(409),
    )
    async def get_pose(session_id: SessionId, caller: Caller) -> Pose:
        await session(session_id, caller)
        src = source()
        return pose_resource(await call(session_id, src.estimate, session_id))

    @router.get(
        "/sessions/{session_id}/trajectory",
        response_model=TrajectoryResponse,
        summary="The trajectory (camera to world of the left camera) as JSON, TUM, KITTI or EuRoC",
        description=(
            "tum / kitti / euroc are the text `slam-service run` writes (trajectory.tum, keyframes.tum); "
            "kitti carries no time. Before the first tracked frame: no poses (the text formats' header "
            "only). `kf_id` is null: the engine gives keyframe poses without their ids."
        ),
        responses={
            200: {
                "description": "the trajectory in the requested format",
                "content": {
                    "text/plain": {"schema": {"type": "string"}},
                    "text/csv": {"schema": {"type": "string"}},
                },
            },
            **problem_responses(409),
        },
    )
    async def get_trajectory(
        session_id: SessionId, query: Annotated[TrajectoryQuery, Query()], caller: Caller
    ) -> Response:
        await session(session_id, caller)
        src = await settled(session_id)
        traj = await call(session_id, src.trajectory, session_id, keyframes=query.keyframes)
        if query.format == "json":
            doc = trajectory_json(session_id, traj, query.keyframes)
            return Response(_json(doc), media_type="application/json")
        base = "keyframes" if query.keyframes else "trajectory"
        text = await asyncio.to_thread(trajectory_text, traj, query.format, f"{base} of {session_id}")
        return Response(
            text,
            media_type=_TEXT_MEDIA[query.format],
            headers=_attachment(f"{base}.{_TRAJECTORY_FILES[query.format]}"),
        )

    # -- map -------------------------------------------------------------------------------------------

    @router.get(
        "/sessions/{session_id}/map",
        response_model=MapResponse,
        summary="The landmarks as JSON (with limit and bbox), binary PLY or a zipped COLMAP text model",
        description=(
            "Colours for RGB-D sessions only. colmap: cameras.txt (the camera the pipeline measures in: the "
            "rectified left camera for stereo), images.txt (the keyframes, with their 2-D observations), "
            "points3D.txt (with tracks) (+ rigs.txt, frames.txt) at the zip's root."
        ),
        responses={
            200: {
                "description": "the map in the requested format",
                "content": {
                    PLY_MEDIA: {"schema": {"type": "string", "format": "binary"}},
                    ZIP_MEDIA: {"schema": {"type": "string", "format": "binary"}},
                },
            },
            **problem_responses(409),
        },
    )
    async def get_map(session_id: SessionId, query: Annotated[MapQuery, Query()], caller: Caller) -> Response:
        record = await session(session_id, caller)
        src = await settled(session_id)
        if query.format == "colmap":  # the landmarks with their observations, read in one query
            kmap = await call(session_id, src.keyframe_map, session_id)
            data = await asyncio.to_thread(colmap_zip, record, kmap)
            return Response(data, media_type=ZIP_MEDIA, headers=_attachment("colmap.zip"))
        points = await call(session_id, src.landmarks, session_id)
        if query.format == "json":
            doc = await asyncio.to_thread(map_json, session_id, points, record.sensor, query)
            return Response(_json(doc), media_type="application/json")
        data = await asyncio.to_thread(
            format_ply, np.asarray(points.p_w).reshape(-1, 3), rgb_of(points, record.sensor)
        )
        return Response(data, media_type=PLY_MEDIA, headers=_attachment("map.ply"))

    # -- events ----------------------------------------------------------------------------------------

    @router.get(
        "/sessions/{session_id}/events",
        response_model=Event,  # puts the event models into the components; the body is the stream below
        response_class=EventStreamResponse,
        summary="Server-Sent Events: poses, keyframes, tracking state; resume with Last-Event-ID",
        description=(
            "Each message has `id:` (the event id), `event:` (its type) and one `data:` line, the JSON of "
            "the event (`x-event-data`). Without Last-Event-ID the stream starts at the oldest event the "
            "service holds; with it, after that id (410 when events after it were dropped). `: keep-alive` "
            "comments come after 15 s of silence. The stream ends after a `session` event (deleted, closed, "
            "failed), or when the service stops (reconnect and resume). Not sent: poses of frames lost "
            "before any map exists, frame errors, and the engine's corrections of earlier keyframes (re-read "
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
            **_problem_content(*V1_PROBLEMS, 404, 409, 410, 503),
        },
    )
    async def get_events(
        session_id: SessionId,
        caller: Caller,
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
        await session(session_id, caller)
        src = source()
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
            stream(session_id, src, events, start),
            headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
        )

    async def stream(session_id: str, src: ResultSource, events: EventLog, cursor: int) -> AsyncIterator[str]:
        loop = asyncio.get_running_loop()
        yield f"retry: {RETRY_MS}\n\n"
        last_sent = last_check = loop.time()
        while True:
            if stopping is not None and stopping.is_set():
                yield ": the service is stopping; reconnect with Last-Event-ID to resume\n\n"
                return
            got = events.after(cursor, limit=batch) if events.last_id > cursor else []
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
            if now - last_check >= check_s:
                last_check = now
                end = await ending(session_id, src, max(cursor, events.last_id) + 1)
                if end is not None:
                    if end:
                        yield end
                    return
            if now - last_sent >= keepalive_s:
                yield ": keep-alive\n\n"
                last_sent = now
            await asyncio.sleep(poll_s)

    async def ending(session_id: str, src: ResultSource, event_id: int) -> str | None:
        """The last message of a stream whose session is gone, closed or failed ('' when the service stops
        without a word), or None to go on."""
        if state.hooks is not src:
            return ""
        try:
            record: SessionRecord = await asyncio.to_thread(
                state.store.get_session, session_id, owner=ANY_OWNER
            )
        except NotFoundError:
            ev = SessionEvent(id=event_id, state="closed", detail="the session was deleted")
            return _frame(ev.id, ev.type, ev.model_dump_json())
        except Exception as e:  # the store is closing with the service: end, the client resumes
            log.info("event stream of session %s ends: %s", session_id, e)
            return ""
        if record.state == "open":
            return None
        detail = "its worker kept dying; see the service log" if record.state == "failed" else None
        ev = SessionEvent(id=event_id, state=record.state, detail=detail)
        return _frame(ev.id, ev.type, ev.model_dump_json())

    # -- ground truth, metrics -------------------------------------------------------------------------

    @router.put(
        "/sessions/{session_id}/ground-truth",
        response_model=GroundTruthAck,
        summary="Store the ground truth: a TUM file of the left camera's poses (camera to world)",
        description=(
            "The body is TUM text, `t tx ty tz qx qy qz qw` a line (`#` comments); a 422 names the line. "
            "201 when the session had none, 200 when it replaces one."
        ),
        openapi_extra={
            "requestBody": {
                "required": True,
                "content": {
                    "text/plain": {
                        "schema": {"type": "string"},
                        "example": "# timestamp tx ty tz qx qy qz qw\n0.000000 0 0 0 0 0 0 1\n",
                    }
                },
            }
        },
        responses={
            201: {"model": GroundTruthAck, "description": "Stored (the first one)"},
            **problem_responses(415),
        },
    )
    async def put_ground_truth(
        request: Request, response: Response, session_id: SessionId, caller: Caller
    ) -> GroundTruthAck:
        await session(session_id, caller)
        value = request.headers.get("content-type")
        media = None if value is None else value.split(";", 1)[0].strip().lower()
        if media is not None and media not in GROUND_TRUTH_MEDIA:
            raise ApiError.unsupported_media_type(media, GROUND_TRUTH_MEDIA)
        body = await request.body()
        gt = await asyncio.to_thread(parse_ground_truth, body)
        path = state.frames.data_dir.exports_dir(session_id) / GROUND_TRUTH_FILE

        def store() -> bool:
            existed = path.is_file()
            write_durable(path, body)
            try:  # deleted meanwhile: take the file back (recovery would remove the directory anyway)
                state.store.get_session(session_id, owner=caller.owner_key_id)
            except NotFoundError:
                path.unlink(missing_ok=True)
                raise
            return existed

        replaced = await asyncio.to_thread(store)
        response.status_code = 200 if replaced else 201
        return GroundTruthAck(
            session_id=session_id,
            poses=len(gt),
            t_first=ns_to_seconds(int(gt.t_ns[0])),
            t_last=ns_to_seconds(int(gt.t_ns[-1])),
        )

    @router.get(
        "/sessions/{session_id}/metrics",
        response_model=MetricsResponse,
        summary="ATE / RPE / drift of the trajectory against the stored ground truth",
        description=(
            "`eval.evaluate` of every tracked frame against the ground truth (poses paired by time within "
            f"{MAX_DT_S} s). align=auto: sim3 for mono sensors, else se3. 409 (type "
            "tag:slam-service,2026:problems/no-ground-truth) while no ground truth was PUT, or when nothing "
            "can be evaluated yet."
        ),
        responses=problem_responses(409),
    )
    async def get_metrics(
        session_id: SessionId, query: Annotated[MetricsQuery, Query()], caller: Caller
    ) -> MetricsResponse:
        record = await session(session_id, caller)
        if query.rpe_unit == "f" and not float(query.rpe_delta).is_integer():
            msg = f"rpe_delta in frames must be a whole number, got {query.rpe_delta:g}"
            raise ApiError.unprocessable(
                f"query.rpe_delta: {msg}", [{"loc": ["query", "rpe_delta"], "msg": msg}]
            )
        path = state.frames.data_dir.exports_dir(session_id) / GROUND_TRUTH_FILE
        try:
            body = await asyncio.to_thread(path.read_bytes)
        except FileNotFoundError:
            raise ApiError(
                409,
                f"session {session_id!r} has no ground truth yet: PUT a TUM file to "
                f"/v1/sessions/{session_id}/ground-truth first",
                type_slug="no-ground-truth",
            ) from None
        src = await settled(session_id)
        est = await call(session_id, src.trajectory, session_id)
        align: AlignMethod
        if query.align == "auto":
            align = "sim3" if record.sensor in MONO_SENSORS else "se3"
        else:
            align = query.align

        def compute() -> MetricsResponse:
            doc = metrics_document(session_id, est, parse_ground_truth(body), align, query)
            return MetricsResponse.model_validate(doc)

        return await asyncio.to_thread(compute)

    return router


def _json(doc: dict[str, Any]) -> bytes:
    """Compact JSON; NaN or infinity is a bug upstream, not something to send."""
    return json.dumps(doc, allow_nan=False, separators=(",", ":")).encode()
