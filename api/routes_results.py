"""What a live session has computed: ``/v1/sessions/{id}/pose``, ``/trajectory``, ``/map``, ``/events``,
``/ground-truth`` and ``/metrics``.

The data comes from the session manager plugged in as the service's hooks (``ServiceState.hooks``, a
``slam_service.service.sessions.SessionManager``); the formats are produced by
:mod:`slam_service.service.results` (what each contains is documented there): these routes add statuses,
headers and media types. Every call is an engine round trip, an fsync or a format's writer, so it runs in a
worker thread. A session being restored (its snapshot's frames replaying) answers 503 with ``Retry-After``
for trajectory, map and metrics: the replayed part would be served as if it were the whole. Another key's
session is a 404, as in ``routes_sessions``.

- pose: the engine's latest estimate. ``covariance`` is the tracker's covariance of that frame's pose
  (``engine.Estimate``), null for a lost frame or when the tracker gives none.
- trajectory: JSON (``TrajectoryResponse``), or TUM / KITTI text (text/plain) or EuRoC csv (text/csv) as an
  attachment named as ``slam-service run`` names its files; ``covariance=true`` adds the keyframes'
  covariances to the JSON (a 422 with a text format: it has no column for them). ``stage``: ``online`` (as
  tracked) or ``final`` (after the final bundle adjustment of ``POST :finish``; 409 before it), by
  default ``final`` once the session is finished, else ``online``. A finished session's stages are the
  files its finish stored (``service.stage_files``): no worker serves them.
- map: JSON (``MapResponse``, with limit and bbox), binary PLY (application/octet-stream) or the zipped
  COLMAP text model (application/zip; 409 when the camera has no COLMAP form); ``stage`` as the
  trajectory's.
- events: Server-Sent Events, :mod:`api.routes_events` (its router is included here).
- ground truth: TUM text (text/plain) or the same poses as JSON (``GroundTruth``, application/json); a
  422 names the TUM line or the JSON pose.
- metrics: the whole trajectory (``stage`` as the trajectory's) against the ground truth; 409 while there
  is none.
"""

from __future__ import annotations

import asyncio
import json
from typing import Annotated, Any, Final, Literal

import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.responses import Response
from pydantic import ValidationError

from api.app import V1_PROBLEMS
from api.dependencies import Caller, State
from api.engine_calls import call, session, settled, source
from api.json_body import decode_json
from api.problems import ApiError, problem_content, problem_responses
from api.routes_events import events_router
from api.routes_sessions import SessionId
from api.schemas import (
    GroundTruth,
    GroundTruthAck,
    MapQuery,
    MapResponse,
    MetricsQuery,
    MetricsResponse,
    Pose,
    ResultStage,
    TrajectoryFormat,
    TrajectoryQuery,
    TrajectoryResponse,
    ns_to_seconds,
    seconds_to_ns,
)
from api.state import ServiceState
from slam_service.messages import Trajectory
from slam_service.service import results, stage_files
from slam_service.service.durable import write_durable
from slam_service.service.engine import (
    Estimate,
    KeyframeMap,
    StageResults,
)
from slam_service.service.finish import FINISH_KIND
from slam_service.service.keys import Principal
from slam_service.service.results import GROUND_TRUTH_FILE, MAX_DT_S
from slam_service.service.store import NotFoundError, SessionRecord

__all__ = ["GROUND_TRUTH_FILE", "colmap_zip", "results_router"]


JSON_MEDIA: Final = "application/json"
TUM_MEDIA: Final = ("text/plain", "application/octet-stream")  # the ground truth's TUM text
TEXT_MEDIA: Final = {"tum": "text/plain", "kitti": "text/plain", "euroc": "text/csv"}
PLY_MEDIA: Final = "application/octet-stream"
ZIP_MEDIA: Final = "application/zip"
# Text bodies are documented as octets (UTF-8 text): api/openapi-client.yaml has openapi-python-client,
# which reads JSON and application/octet-stream bodies only, treat them as bytes.
TEXT_SCHEMA: Final = {"type": "string", "format": "binary"}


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


# ------------------------------------------------------------------------------------ the service's results
def colmap_zip(record: SessionRecord, kmap: KeyframeMap) -> bytes:
    """``results.colmap_zip`` of the session; 409 when the model has no COLMAP form."""
    try:
        return results.colmap_zip(record.id, record.sensor, kmap)
    except results.NotRepresentable as e:
        raise ApiError(409, str(e), type_slug="not-representable") from None


def ground_truth_problem(e: results.GroundTruthError) -> ApiError:
    """The 422 of a ground truth: ``loc`` names the TUM line, the JSON pose, or the body."""
    if e.line is not None:
        loc: list[str | int] = ["body", f"line {e.line}"]
    elif e.pose is not None:
        loc = ["body", "poses", e.pose]
    else:
        loc = ["body"]
    return ApiError.unprocessable(str(e), [{"loc": loc, "msg": str(e)}])


def read_ground_truth_body(body: bytes, media: str | None) -> tuple[Trajectory, bytes]:
    """The ground truth of a PUT body (JSON or TUM text) and its stored form (TUM text)."""
    try:
        if media is not None and _is_json(media):
            try:
                doc = GroundTruth.model_validate_json(body)
            except ValidationError as e:
                raise ApiError.from_validation_error(e, ("body",)) from None
            # The parse above keeps the last of two equal keys: a repeated key is a 422 naming it.
            decode_json(body)
            gt = results.ground_truth_from_poses(
                [seconds_to_ns(p.t) for p in doc.poses],
                [p.position for p in doc.poses],
                [p.quaternion for p in doc.poses],
            )
            return gt, results.ground_truth_tum(gt)
        return results.parse_ground_truth(body), body
    except results.GroundTruthError as e:
        raise ground_truth_problem(e) from None


def _is_json(media: str) -> bool:
    return media == JSON_MEDIA or (media.startswith("application/") and media.endswith("+json"))


def _json(doc: dict[str, Any]) -> bytes:
    """Compact JSON; NaN or infinity is a bug upstream, not something to send."""
    return json.dumps(doc, allow_nan=False, separators=(",", ":")).encode()


def _attachment(name: str) -> dict[str, str]:
    return {"Content-Disposition": f'attachment; filename="{name}"'}


results_router = APIRouter(tags=["results"], responses=problem_responses(404, 503))
"""The result routes (mounted under /v1)."""


# -- pose, trajectory ------------------------------------------------------------------------------------
@results_router.get(
    "/sessions/{session_id}/pose",
    response_model=Pose,
    summary="The latest pose estimate of the left camera with its tracking state",
    description=(
        "`covariance`: the tracker's 6x6 covariance of the pose (rx ry rz tx ty tz, right perturbation "
        "as gtsam's Pose3), null for a lost frame or when the tracker gives none."
    ),
    responses=problem_responses(409),
)
async def get_pose(session_id: SessionId, state: State, caller: Caller) -> Pose:
    await session(state, session_id, caller)
    src = source(state)
    return pose_resource(await call(session_id, src.estimate, session_id))


@results_router.get(
    "/sessions/{session_id}/trajectory",
    response_model=TrajectoryResponse,
    summary="The trajectory (camera to world of the left camera) as JSON, TUM, KITTI or EuRoC",
    description=(
        "tum / kitti / euroc are the text `slam-service run` writes (trajectory.tum, keyframes.tum); "
        "kitti carries no time. Before the first tracked frame: no poses (the text formats' header "
        "only). `kf_id` is null: the engine gives keyframe poses without their ids. `covariance=true` "
        "(json only) adds each keyframe pose's 6x6 covariance from the backend's window. `stage`: online "
        "(as tracked) or final (after the final bundle adjustment of POST /v1/sessions/{id}:finish; a 409 "
        "of type not-finished before it); by default final once the session is finished, else online. "
        "A finished session's final trajectory is byte for byte what `slam-service run --final-ba` writes "
        "for the same frames."
    ),
    responses={
        200: {
            "description": "the trajectory in the requested format",
            "content": {
                "text/plain": {"schema": TEXT_SCHEMA},
                "text/csv": {"schema": TEXT_SCHEMA},
            },
        },
        **problem_responses(409),
    },
)
async def get_trajectory(
    session_id: SessionId, query: Annotated[TrajectoryQuery, Query()], state: State, caller: Caller
) -> Response:
    return await trajectory_response(
        state, session_id, caller, query.format, query.keyframes, query.covariance, query.stage
    )


async def stored_stage(
    state: ServiceState, session_id: str, stage: ResultStage | None
) -> StageResults | None:
    """The results of ``stage`` a finished session stored (``stage_files``; None: ``final``); None for a
    session not finished, whose online results its engine serves. ``stage=final`` before the finish is a
    409 saying whether a finish runs; any other stage while one runs a 503 with ``Retry-After``."""
    exports = state.frames.data_dir.exports_dir(session_id)
    if await asyncio.to_thread(stage_files.is_finished, exports):
        try:
            return await asyncio.to_thread(stage_files.read_stage, exports, stage or "final")
        except stage_files.StageFileError as e:
            raise ApiError(500, f"session {session_id!r}: its stored results do not read: {e}") from None
    op = await asyncio.to_thread(state.store.session_operation, session_id, FINISH_KIND)
    if stage != "final":
        if op is not None and not op.done:
            # the worker holds its pipeline for the adjustment: a read would wait for it, then time out
            raise ApiError.unavailable(
                f"session {session_id!r} is being finished (operation {op.id!r}): its results are served "
                "again once the final bundle adjustment is done; retry shortly",
                retry_after_s=2,
            )
        return None
    if op is not None and not op.done:
        why = f"it is being finished: poll operation {op.id!r} (GET /v1/operations/{op.id}) until it is done"
    elif op is not None:
        why = f"its finish operation {op.id!r} {op.state}; POST /v1/sessions/{session_id}:finish again"
    else:
        why = f"POST /v1/sessions/{session_id}:finish runs the final bundle adjustment"
    raise ApiError(
        409,
        f"session {session_id!r} has no final results yet: {why}",
        type_slug="not-finished",
    )


async def trajectory_response(
    state: ServiceState,
    session_id: str,
    caller: Principal,
    fmt: TrajectoryFormat,
    keyframes: bool,
    covariance: bool = False,
    stage: ResultStage | None = None,
) -> Response:
    """The trajectory of ``session_id`` in ``fmt`` at ``stage`` (module docstring); the text formats as an
    attachment named as ``slam-service run`` names its files. ``covariance``: JSON and the online stage
    only (422 otherwise)."""
    if covariance and fmt != "json":
        msg = f"covariance=true needs format=json: {fmt} has no column for a covariance"
        raise ApiError.unprocessable(msg, [{"loc": ["query", "covariance"], "msg": msg}])
    await session(state, session_id, caller)
    stored = await stored_stage(state, session_id, stage)
    if covariance and stored is not None and stage != "online":
        msg = (
            f"covariance=true needs stage=online: session {session_id!r} is finished, and its final "
            "bundle adjustment computes no covariances"
        )
        raise ApiError.unprocessable(msg, [{"loc": ["query", "covariance"], "msg": msg}])
    if stored is not None and not covariance:
        traj = stored.keyframes if keyframes else stored.trajectory
    else:
        src = await settled(state, session_id)
        traj = await call(session_id, src.trajectory, session_id, keyframes=keyframes)
    if fmt == "json":
        covs = None
        if covariance:
            src = await settled(state, session_id)
            covs = await call(session_id, src.keyframe_covariances, session_id)
        doc = results.trajectory_document(session_id, traj, keyframes, covs)
        return Response(_json(doc), media_type=JSON_MEDIA)
    base = "keyframes" if keyframes else "trajectory"
    text = await asyncio.to_thread(results.trajectory_text, traj, fmt, f"{base} of {session_id}")
    return Response(
        text, media_type=TEXT_MEDIA[fmt], headers=_attachment(f"{base}.{results.TRAJECTORY_SUFFIX[fmt]}")
    )


# One operation per text format as well: a client generated from the OpenAPI document parses a 200 by
# the one media type its operation declares (openapi-python-client reads the first it knows).
Keyframes = Annotated[bool, Query(description="keyframe poses only")]
Stage = Annotated[
    ResultStage | None,
    Query(
        description="online | final (after POST :finish; 409 before); default: final once finished, else online"
    ),
]
_TEXT_PROBLEMS: Final = {**problem_content(*V1_PROBLEMS, 404, 409, 503)}


def _one_media(media: str, schema: dict[str, Any], what: str) -> dict[str, Any]:
    """The route arguments of a GET whose 200 has one media type (and problem+json errors)."""
    return {
        "methods": ["GET"],
        "response_class": Response,
        "responses": {200: {"description": what, "content": {media: {"schema": schema}}}, **_TEXT_PROBLEMS},
    }


_TRAJECTORY_TEXT: Final[dict[results.TextFormat, tuple[str, str]]] = {
    "tum": ("TUM text (`t tx ty tz qx qy qz qw`)", "TUM text, as `slam-service run` writes trajectory.tum"),
    "kitti": (
        "KITTI text (12 numbers a line, no time)",
        "KITTI text: the 3x4 [R | t] of each pose, row-major",
    ),
    "euroc": ("EuRoC csv (`#timestamp [ns],p_x,...,q_z`)", "EuRoC / ASL csv, timestamps in ns"),
}


def _add_trajectory_text_route(fmt: results.TextFormat, summary: str, what: str) -> None:
    async def endpoint(
        session_id: SessionId,
        state: State,
        caller: Caller,
        keyframes: Keyframes = False,
        stage: Stage = None,
    ) -> Response:
        return await trajectory_response(state, session_id, caller, fmt, keyframes, stage=stage)

    results_router.add_api_route(
        f"/sessions/{{session_id}}/trajectory/{fmt}",
        endpoint,
        name=f"get_trajectory_{fmt}",
        summary=f"The trajectory as {summary}, as `?format={fmt}`",
        **_one_media(TEXT_MEDIA[fmt], TEXT_SCHEMA, what),
    )


for _fmt, (_summary, _what) in _TRAJECTORY_TEXT.items():
    _add_trajectory_text_route(_fmt, _summary, _what)


# -- map -------------------------------------------------------------------------------------------


@results_router.get(
    "/sessions/{session_id}/map",
    response_model=MapResponse,
    summary="The landmarks as JSON (with limit and bbox), binary PLY or a zipped COLMAP text model",
    description=(
        "Colours for RGB-D sessions only. colmap: cameras.txt (the camera the pipeline measures in: the "
        "rectified left camera for stereo), images.txt (the keyframes, with their 2-D observations), "
        "points3D.txt (with tracks) (+ rigs.txt, frames.txt) at the zip's root. `stage`: online | final "
        "(after POST /v1/sessions/{id}:finish; a 409 before it), by default final once finished."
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
async def get_map(
    session_id: SessionId, query: Annotated[MapQuery, Query()], state: State, caller: Caller
) -> Response:
    return await map_response(state, session_id, caller, query)


async def map_response(state: ServiceState, session_id: str, caller: Principal, query: MapQuery) -> Response:
    """The map of ``session_id`` as ``query`` asks; PLY and COLMAP as attachments."""
    record = await session(state, session_id, caller)
    stored = await stored_stage(state, session_id, query.stage)
    if query.format == "colmap":  # the landmarks with their observations, read in one query
        if stored is not None:
            kmap = stored.map
        else:
            kmap = await call(session_id, (await settled(state, session_id)).keyframe_map, session_id)
        data = await asyncio.to_thread(colmap_zip, record, kmap)
        return Response(data, media_type=ZIP_MEDIA, headers=_attachment("colmap.zip"))
    if stored is not None:
        points = stored.points
    else:
        points = await call(session_id, (await settled(state, session_id)).landmarks, session_id)
    if query.format == "json":
        doc = await asyncio.to_thread(
            results.map_document, session_id, points, record.sensor, query.box, query.effective_limit
        )
        return Response(_json(doc), media_type=JSON_MEDIA)
    data = await asyncio.to_thread(results.map_ply, points, record.sensor)
    return Response(data, media_type=PLY_MEDIA, headers=_attachment("map.ply"))


_MAP_FILES: Final[dict[Literal["ply", "colmap"], tuple[str, str, str]]] = {
    "ply": (
        PLY_MEDIA,
        "The landmarks as binary PLY (colours for RGB-D)",
        "binary little-endian PLY of the landmarks",
    ),
    "colmap": (
        ZIP_MEDIA,
        "The map as a zipped COLMAP text model",
        "a zip of the COLMAP text model at its root: cameras.txt, images.txt (the keyframes with their "
        "observations), points3D.txt (with tracks)",
    ),
}


def _add_map_file_route(fmt: Literal["ply", "colmap"], media: str, summary: str, what: str) -> None:
    async def endpoint(session_id: SessionId, state: State, caller: Caller, stage: Stage = None) -> Response:
        return await map_response(state, session_id, caller, MapQuery(format=fmt, stage=stage))

    results_router.add_api_route(
        f"/sessions/{{session_id}}/map/{fmt}",
        endpoint,
        name=f"get_map_{fmt}",
        summary=f"{summary}, as `?format={fmt}`",
        **_one_media(media, {"type": "string", "format": "binary"}, what),
    )


for _map_fmt, (_media, _summary, _what) in _MAP_FILES.items():
    _add_map_file_route(_map_fmt, _media, _summary, _what)


results_router.include_router(events_router)  # between the map and the ground truth in the document


# -- ground truth, metrics -------------------------------------------------------------------------------
_TUM_EXAMPLE: Final = "# timestamp tx ty tz qx qy qz qw\n0.000000 0 0 0 0 0 0 1\n"


_GT_RESPONSES: Final = {
    201: {"model": GroundTruthAck, "description": "Stored (the first one)"},
    **problem_responses(415, 422),
}
_GT_DESCRIPTION: Final = (
    "Timestamps must not decrease. 201 when the session had none, 200 when it replaces one (in either form)."
)


# Each form is its own operation in the OpenAPI document (either takes both): a client generated from it
# (openapi-python-client) has one function per request body.
@results_router.put(
    "/sessions/{session_id}/ground-truth",
    response_model=GroundTruthAck,
    summary="Store the ground truth: the left camera's poses (camera to world) as JSON or TUM text",
    description=(
        "JSON (application/json): the poses as numbers, quaternions (w, x, y, z); a 422 names the pose. "
        "With `Content-Type: text/plain` the body is TUM text, as PUT .../ground-truth/tum. "
        + _GT_DESCRIPTION
    ),
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {JSON_MEDIA: {"schema": {"$ref": f"#/components/schemas/{GroundTruth.__name__}"}}},
        }
    },
    responses=_GT_RESPONSES,
)
async def put_ground_truth(
    request: Request, response: Response, session_id: SessionId, state: State, caller: Caller
) -> GroundTruthAck:
    return await store_ground_truth(request, response, state, session_id, caller)


@results_router.put(
    "/sessions/{session_id}/ground-truth/tum",
    response_model=GroundTruthAck,
    summary="Store the ground truth as a TUM file of the left camera's poses (camera to world)",
    description=(
        "TUM text (text/plain or application/octet-stream): `t tx ty tz qx qy qz qw` a line (`#` comments); "
        "a 422 names the line. " + _GT_DESCRIPTION
    ),
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"text/plain": {"schema": TEXT_SCHEMA, "example": _TUM_EXAMPLE}},
        }
    },
    responses=_GT_RESPONSES,
)
async def put_ground_truth_tum(
    request: Request, response: Response, session_id: SessionId, state: State, caller: Caller
) -> GroundTruthAck:
    return await store_ground_truth(request, response, state, session_id, caller, TUM_MEDIA)


async def store_ground_truth(
    request: Request,
    response: Response,
    state: ServiceState,
    session_id: str,
    caller: Principal,
    accepted: tuple[str, ...] = (*TUM_MEDIA, JSON_MEDIA),
) -> GroundTruthAck:
    """Read the body by its Content-Type (none: TUM text, as ``curl -T`` sends it) and store it."""
    await session(state, session_id, caller)
    value = request.headers.get("content-type")
    media = None if value is None else value.split(";", 1)[0].strip().lower()
    if media is not None and media not in accepted and not (JSON_MEDIA in accepted and _is_json(media)):
        raise ApiError.unsupported_media_type(media, accepted)
    body = await request.body()
    gt, stored = await asyncio.to_thread(read_ground_truth_body, body, media)
    path = results.ground_truth_path(state.frames.data_dir.exports_dir(session_id))

    def store() -> bool:
        existed = path.is_file()
        write_durable(path, stored)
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


@results_router.get(
    "/sessions/{session_id}/metrics",
    response_model=MetricsResponse,
    summary="ATE / RPE / drift of the trajectory against the stored ground truth",
    description=(
        "`eval.evaluate` of every tracked frame against the ground truth (poses paired by time within "
        f"{MAX_DT_S} s). align=auto: sim3 for mono sensors, else se3. 409 (type "
        "tag:slam-service,2026:problems/no-ground-truth) while no ground truth was PUT, or when nothing "
        "can be evaluated yet. `stage`: the trajectory evaluated, online | final (after "
        "POST /v1/sessions/{id}:finish; a 409 of type not-finished before it), by default final once "
        "finished."
    ),
    responses=problem_responses(409),
)
async def get_metrics(
    session_id: SessionId, query: Annotated[MetricsQuery, Query()], state: State, caller: Caller
) -> MetricsResponse:
    record = await session(state, session_id, caller)
    if query.rpe_unit == "f" and not float(query.rpe_delta).is_integer():
        msg = f"rpe_delta in frames must be a whole number, got {query.rpe_delta:g}"
        raise ApiError.unprocessable(f"query.rpe_delta: {msg}", [{"loc": ["query", "rpe_delta"], "msg": msg}])
    exports = state.frames.data_dir.exports_dir(session_id)
    try:
        gt = await asyncio.to_thread(results.read_ground_truth, exports)
    except results.GroundTruthError as e:  # stored files were read when they were PUT
        raise ground_truth_problem(e) from None
    if gt is None:
        raise ApiError(
            409,
            f"session {session_id!r} has no ground truth yet: PUT a TUM file or its JSON form to "
            f"/v1/sessions/{session_id}/ground-truth first",
            type_slug="no-ground-truth",
        )
    stored = await stored_stage(state, session_id, query.stage)
    if stored is not None:
        est = stored.trajectory
    else:
        src = await settled(state, session_id)
        est = await call(session_id, src.trajectory, session_id)
    align = results.alignment(record.sensor, query.align)

    def compute() -> MetricsResponse:
        try:
            doc = results.metrics_document(session_id, est, gt, align, query.rpe_delta, query.rpe_unit)
        except results.NothingToEvaluate as e:
            raise ApiError(409, str(e), type_slug="nothing-to-evaluate") from None
        return MetricsResponse.model_validate(doc)

    return await asyncio.to_thread(compute)
