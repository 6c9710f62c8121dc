"""``POST /v1/uploads``, ``GET /v1/operations/{id}``, ``POST /v1/operations/{id}:cancel``: batch uploads as
long-running operations (AIP-151; the runner is ``slam_service.service.operations``).

The upload is ``multipart/form-data`` with the file ``archive`` (zip, tar or tar.gz of a TUM RGB-D, EuRoC or
KITTI sequence), the fields ``sensor`` and optional ``format``, and an optional file ``camera``
(camera.yaml). The body is parsed as it streams in (:mod:`api.upload_form`) and the archive is spooled
straight into the data directory (never held in memory), hashed on the way; the route's body limit is
``settings.max_upload_bytes`` (413), which the route enforces itself. What can be known before accepting is a 422 at once: missing or
unknown parts, an invalid sensor or format, a camera.yaml that does not parse (its line is named), an
archive that is not a zip / tar / tar.gz by its first bytes. Everything that needs the archive opened
(path traversal, links, zip bombs, sizes, unknown layout, missing calibration, frames that do not match
the calibration) fails the operation with an error saying what was wrong.

The answer is 202 with ``Location: /v1/operations/{id}`` and the operation. With an ``Idempotency-Key``
header, the same request again (same key, sensor, format and archive and camera bytes) returns the same
operation; another request under a used key is a 409.

The operation stores the archive's ground truth as its session's and closes the session when it succeeds
(later frames and samples: 409); deleting the session mid-run cancels the operation
(``slam_service.service.operations``, module docstring).

``GET /v1/operations/{id}`` also answers the ``finish`` operations of ``POST /v1/sessions/{id}:finish``
(``api.routes_finish``), which the same runner runs; they cannot be cancelled (409).

Operations run only where a session manager runs the sessions (``SessionManager`` as the app's hooks):
without one, ``POST /v1/uploads`` answers 503. The runner starts with the app (the router's lifespan, after
the store opened, resuming unfinished operations), with the :class:`RunnerOptions` of
:func:`configure_uploads`, and stops before the store closes; it lives in ``app.state.uploads``.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
from collections.abc import AsyncIterator, Mapping
from contextlib import asynccontextmanager
from dataclasses import dataclass
from typing import Annotated, Any, Final

from fastapi import APIRouter, Depends, FastAPI, Header, Path, Request, Response
from pydantic import ValidationError
from python_multipart.multipart import parse_options_header

from api.dependencies import Caller, State
from api.problems import ApiError, error_items, problem_responses, summarise
from api.routes_frames import check_images
from api.routes_sessions import check_pixel_limit
from api.schemas import (
    ID_PATTERN,
    Operation,
    OperationError,
    OperationMetadata,
    OperationResult,
    SessionCreate,
    UploadOptions,
    utc_from_ns,
)
from api.settings import Settings
from api.state import ServiceState
from api.upload_form import UploadForm, check_archive_head, limited, too_large
from slam_service.io.camera_yaml import CameraYamlError, parse_camera_yaml
from slam_service.io.sequence_source import ArchiveLimits
from slam_service.service.finish import FINISH_KIND
from slam_service.service.operations import BatchSessions, FrameCheck, OperationRunner, SetupValidator
from slam_service.service.store import NotFoundError, OperationRecord
from slam_service.service.upload_errors import INVALID_ARGUMENT, UploadError
from slam_service.service.upload_staging import KIND, StagedUpload

log = logging.getLogger("api.routes_uploads")

_MULTIPART: Final = "multipart/form-data"
UNLIMITED_BODY: Final = 2**63 - 1

OperationId = Annotated[str, Path(pattern=ID_PATTERN, description="operation id (from POST /v1/uploads)")]
IdempotencyHeader = Annotated[
    str | None,
    Header(
        alias="Idempotency-Key",
        pattern=r"^[\x21-\x7e]{1,255}$",
        description="1-255 printable ASCII: the same request with the same key returns the same operation",
    ),
]

_LOCATION_HEADER: Final = {
    "Location": {"description": "path of the operation, /v1/operations/{id}", "schema": {"type": "string"}}
}
_BODY_DOC: Final = {
    "requestBody": {
        "required": True,
        "description": "the sequence archive, the sensor to run it with, optional format and camera.yaml",
        "content": {
            _MULTIPART: {
                "schema": {
                    "type": "object",
                    "required": ["archive", "sensor"],
                    "properties": {
                        "archive": {
                            "type": "string",
                            "format": "binary",
                            "description": "zip, tar or tar.gz of a TUM RGB-D, EuRoC or KITTI sequence, at "
                            "the root or inside one top-level folder",
                        },
                        "sensor": {
                            "type": "string",
                            "enum": [
                                "mono",
                                "stereo",
                                "rgbd",
                                "mono-inertial",
                                "stereo-inertial",
                                "rgbd-inertial",
                            ],
                            "description": "which streams of the sequence to use",
                        },
                        "format": {
                            "type": "string",
                            "enum": ["auto", "tum", "euroc", "kitti"],
                            "default": "auto",
                            "description": "auto (detected from the layout) | tum | euroc | kitti",
                        },
                        "odometry": {
                            "type": "boolean",
                            "default": False,
                            "description": "fuse the sequence's wheel odometry (odometry.csv), any sensor",
                        },
                        "gps": {
                            "type": "boolean",
                            "default": False,
                            "description": "fuse the sequence's GPS fixes (gps.csv); mono needs odometry too",
                        },
                        "camera": {
                            "type": "string",
                            "format": "binary",
                            "description": "camera.yaml; without it the archive's camera.yaml or the "
                            "layout's own calibration is used",
                        },
                    },
                },
                "encoding": {
                    "archive": {"contentType": "application/zip, application/x-tar, application/gzip"}
                },
            }
        },
    }
}


# ----------------------------------------------------------------------------------- the resources
def operation_location(op_id: str) -> str:
    return f"/v1/operations/{op_id}"


def operation_resource(record: OperationRecord) -> Operation:
    """The API resource of a stored upload or finish operation (metadata from its row and its stored
    progress)."""
    md = record.metadata
    metadata = OperationMetadata(
        kind="finish" if record.kind == FINISH_KIND else "upload",
        state=record.state,
        stage=md["stage"],
        frames_total=md.get("frames_total"),
        frames_done=md.get("frames_done", 0),
        fps=md.get("fps"),
        session_id=record.session_id,
        sensor=md["sensor"],
        format=md.get("format"),
        cancel_requested=record.cancel_requested,
        create_time=utc_from_ns(record.created_ns),
        update_time=utc_from_ns(record.updated_ns),
    )
    return Operation(
        name=f"operations/{record.id}",
        done=record.done,
        metadata=metadata,
        response=None if record.response is None else OperationResult.model_validate(record.response),
        error=None if record.error is None else OperationError.model_validate(record.error),
    )


def _options(fields: Mapping[str, bytes]) -> UploadOptions:
    doc: dict[str, Any] = {}
    for name in ("sensor", "format", "odometry", "gps"):
        if name in fields:
            try:
                doc[name] = fields[name].decode("utf-8")
            except UnicodeDecodeError:
                raise ApiError.unprocessable(
                    f"{name}: not UTF-8 text", [{"loc": ["body", name], "msg": "not UTF-8 text"}]
                ) from None
    for name in ("odometry", "gps"):  # form fields are text: the booleans are spelled true / false
        if name in doc:
            if doc[name] not in ("true", "false"):
                msg = f"must be true or false, got {doc[name][:20]!r}"
                raise ApiError.unprocessable(f"{name}: {msg}", [{"loc": ["body", name], "msg": msg}])
            doc[name] = doc[name] == "true"
    try:
        return UploadOptions.model_validate(doc)
    except ValidationError as e:
        raise ApiError.from_validation_error(e, ("body",)) from None


def _check_camera(data: bytes) -> None:
    try:
        parse_camera_yaml(data.decode("utf-8-sig"), "camera.yaml")
    except UnicodeDecodeError as e:
        msg = f"camera.yaml is not UTF-8 text ({e.reason})"
        raise ApiError.unprocessable(msg, [{"loc": ["body", "camera"], "msg": msg}]) from None
    except CameraYamlError as e:
        raise ApiError.unprocessable(str(e), [{"loc": ["body", "camera"], "msg": str(e)}]) from None


def request_sha256(options: UploadOptions, archive_sha256: str, camera: bytes | None) -> str:
    """What an Idempotency-Key is bound to: sensor, format, the aiding sensors asked for and the archive's
    and camera's bytes."""
    doc: dict[str, Any] = {
        "sensor": options.sensor,
        "format": options.format,
        "archive_sha256": archive_sha256,
        "camera_sha256": None if camera is None else hashlib.sha256(camera).hexdigest(),
    }
    if options.odometry or options.gps:  # absent when off: the digests of earlier requests still match
        doc["aiding"] = {"odometry": options.odometry, "gps": options.gps}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


# ---------------------------------------------------------------------------------- checks for the runner
def setup_validator(max_image_pixels: int) -> SetupValidator:
    """The runner's setup check: the session schema of ``POST /v1/sessions`` and the pixel limit."""

    def validate(doc: dict[str, Any]) -> dict[str, Any]:
        try:
            body = SessionCreate.model_validate(doc)
        except ValidationError as e:
            items = error_items(e.errors(include_url=False, include_input=False))
            raise UploadError(
                INVALID_ARGUMENT,
                f"the sequence's calibration is not a valid session setup: {summarise(items)}",
            ) from None
        try:
            check_pixel_limit(body, max_image_pixels)
        except ApiError as e:
            raise UploadError(INVALID_ARGUMENT, e.detail) from None
        return body.model_dump(mode="json")

    return validate


def frame_checker(max_image_pixels: int) -> FrameCheck:
    """The runner's frame check: image headers against the cameras and the pixel limit (as PUT frames)."""
    cache: dict[int, tuple[dict[str, Any], SessionCreate]] = {}

    def check(doc: dict[str, Any], parts: Mapping[str, bytes]) -> None:
        hit = cache.get(id(doc))
        if hit is None or hit[0] is not doc:
            cache.clear()
            hit = cache[id(doc)] = (doc, SessionCreate.model_validate(doc))
        try:
            check_images(dict(parts), hit[1], max_image_pixels)
        except ApiError as e:
            raise UploadError(INVALID_ARGUMENT, e.detail) from None

    return check


def archive_limits(settings: Settings) -> ArchiveLimits:
    """``io.sequence_source.ArchiveLimits`` from the service settings."""
    return ArchiveLimits(
        max_member_bytes=settings.max_archive_member_bytes,
        max_total_bytes=settings.max_archive_total_bytes,
        max_members=settings.max_archive_members,
        max_compression_ratio=settings.max_archive_compression_ratio,
    )


# ------------------------------------------------------------------------------------------- routes
@dataclass(frozen=True)
class RunnerOptions:
    """How many uploads run at once, and how many frames an upload reads ahead of its engine."""

    max_parallel: int = 1
    max_ahead: int = 16


def configure_uploads(app: FastAPI, options: RunnerOptions) -> None:
    """Set the runner's options of ``app`` (before it starts; the defaults otherwise)."""
    app.state.upload_options = options


class Uploads:
    """The runner once started (at the app's start-up, on the open store and the session manager), or why
    there is none."""

    def __init__(self) -> None:
        self.runner: OperationRunner | None = None
        self.reason = "the service is not started; retry shortly"

    def start(self, state: ServiceState, options: RunnerOptions) -> None:
        hooks = state.hooks
        if not isinstance(hooks, BatchSessions):
            self.reason = "batch uploads need the session manager, and this server runs without one"
            log.warning("uploads are disabled: the service has no session manager as its hooks")
            return
        settings = state.settings
        runner = OperationRunner(
            state.frames,
            hooks,
            limits=archive_limits(settings),
            validate_setup=setup_validator(settings.max_image_pixels),
            check_frame=frame_checker(settings.max_image_pixels),
            on_frame=state.counters.frame,
            max_parallel=options.max_parallel,
            max_ahead=options.max_ahead,
        )
        runner.start()
        self.runner = runner

    def stop(self) -> None:
        runner, self.runner = self.runner, None
        self.reason = "the service is stopping"
        if runner is not None:
            runner.shutdown()


@asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    uploads = app.state.uploads = Uploads()
    options = getattr(app.state, "upload_options", RunnerOptions())
    await asyncio.to_thread(uploads.start, app.state.service, options)
    try:
        yield
    finally:
        await asyncio.to_thread(uploads.stop)


def upload_runner(request: Request) -> OperationRunner:
    """The app's running operation runner, else 503 saying why there is none."""
    uploads: Uploads | None = getattr(request.app.state, "uploads", None)
    if uploads is None or uploads.runner is None:
        raise ApiError.unavailable(Uploads().reason if uploads is None else uploads.reason)
    return uploads.runner


uploads_router = APIRouter(tags=["uploads"], lifespan=_lifespan, responses=problem_responses(503))
"""The upload and operation routes (mounted under /v1)."""


@uploads_router.post(
    "/uploads",
    status_code=202,
    response_model=Operation,
    summary="Upload a sequence archive; it becomes a session in a long-running operation",
    description=(
        "The operation's session has the operation's id. The archive's ground truth (TUM "
        "`groundtruth.txt`, EuRoC `state_groundtruth_estimate0`, KITTI poses), if it has one, becomes the "
        "session's: its metrics answer without a `PUT .../ground-truth`. Once the operation succeeded, "
        "its session is `closed`: it holds the upload's result, and frames or samples sent to it later "
        "are refused with a 409. Deleting the session while the operation runs stops its worker at once; "
        "the operation ends `cancelled` (error code 1) naming the deleted session."
    ),
    openapi_extra=_BODY_DOC,
    # The app's limit (settings.max_body_bytes) is lifted here: the route enforces the app's
    # settings.max_upload_bytes itself while it streams (a route's own limit is fixed at import time).
    max_body_size=UNLIMITED_BODY,
    responses={
        202: {"description": "Accepted: poll the operation", "headers": _LOCATION_HEADER},
        **problem_responses(409, 415),
    },
)
async def create_upload(
    request: Request,
    response: Response,
    caller: Caller,
    state: State,
    runner: Annotated[OperationRunner, Depends(upload_runner)],
    idempotency_key: IdempotencyHeader = None,
) -> Operation:
    limit = state.settings.max_upload_bytes
    length = request.headers.get("content-length", "")
    if length.isdigit() and int(length) > limit:  # before anything else, as a body limiter answers
        raise too_large(limit)
    value = request.headers.get("content-type")
    media = None if value is None else value.split(";", 1)[0].strip().lower()
    if media != _MULTIPART:
        raise ApiError.unsupported_media_type(media, [_MULTIPART])
    _, params = parse_options_header(value)
    boundary = params.get(b"boundary")
    if not boundary:
        raise ApiError.bad_request("the multipart Content-Type has no boundary")
    staged: StagedUpload = await asyncio.to_thread(runner.stage)
    submitted = False
    try:
        spool = await asyncio.to_thread(open, staged.spool_path, "xb")
        try:
            form = UploadForm(boundary, spool)
            await form.read(limited(request.stream(), limit))
        finally:
            await asyncio.to_thread(spool.close)
        if not form.has_archive:
            form.errors.append(
                {"loc": ["body", "archive"], "msg": "part 'archive' (the sequence) is required"}
            )
        if "sensor" not in form.fields:
            form.errors.append({"loc": ["body", "sensor"], "msg": "field 'sensor' is required"})
        if form.errors:
            raise ApiError.unprocessable(summarise(form.errors), form.errors)
        options = _options(form.fields)
        check_archive_head(bytes(form.archive_head), form.archive_bytes)
        camera = form.fields.get("camera")
        if camera is not None:
            await asyncio.to_thread(_check_camera, camera)  # up to 1 MiB of YAML: not on the loop
            await asyncio.to_thread(staged.camera_path.write_bytes, camera)
        digest = request_sha256(options, form.archive_sha256, camera)

        def submit() -> tuple[OperationRecord, bool]:
            return runner.submit(
                staged,
                archive_name=form.archive_filename,
                sensor=options.sensor,
                format=options.format,
                odometry=options.odometry,
                gps=options.gps,
                owner_key_id=caller.owner_key_id,
                idempotency_key=idempotency_key,
                request_sha256=None if idempotency_key is None else digest,
            )

        submitted = True  # submit discards the staging folder itself on any outcome but success
        try:
            record, _ = await asyncio.to_thread(submit)
        except UploadError as e:
            raise ApiError.unprocessable(e.message) from None
    finally:
        if not submitted:
            await asyncio.to_thread(runner.discard, staged)
    response.headers["Location"] = operation_location(record.id)
    return operation_resource(record)


def _get(state: ServiceState, op_id: str, owner: str | None) -> OperationRecord:
    record = state.store.get_operation(op_id, owner=owner)
    if record.kind not in (KIND, FINISH_KIND):
        raise NotFoundError(f"operation {op_id!r} not found")
    return record


@uploads_router.get(
    "/operations/{operation_id}",
    response_model=Operation,
    summary="An operation: its progress, then its response or error once done",
    responses=problem_responses(404),
)
async def get_operation(operation_id: OperationId, state: State, caller: Caller) -> Operation:
    return operation_resource(await asyncio.to_thread(_get, state, operation_id, caller.owner_key_id))


@uploads_router.post(
    "/operations/{operation_id}:cancel",
    response_model=Operation,
    summary="Ask an operation to stop (checked between frames); a finished one is unchanged",
    description=(
        "An upload stops between two frames. A finish cannot be cancelled (409): its session is closed "
        "already, and the final bundle adjustment runs in one piece."
    ),
    responses=problem_responses(404, 409),
)
async def cancel_operation(operation_id: OperationId, state: State, caller: Caller) -> Operation:
    def cancel() -> OperationRecord:
        record = _get(state, operation_id, caller.owner_key_id)
        if record.kind == FINISH_KIND and not record.done:
            raise ApiError(
                409,
                f"operation {operation_id!r} finishes session {record.session_id!r}: it cannot be "
                "cancelled (the session is closed, and its final bundle adjustment runs in one piece)",
                type_slug="not-cancellable",
            )
        return state.store.request_cancel(operation_id, owner=caller.owner_key_id)

    return operation_resource(await asyncio.to_thread(cancel))
