"""``POST /v1/sessions/{id}/imu``, ``/odometry``, ``/gps``: batches of timestamped samples.

Bodies are JSON arrays (``api.schemas.ImuBatch`` / ``OdometryBatch`` / ``GpsBatch``: finite values, sane
magnitudes, timestamps strictly increasing), or for IMU a ``text/csv`` body in EuRoC column order
(``timestamp [ns], w_x, w_y, w_z, a_x, a_y, a_z``, ``slam_service.io.imu_csv``), to ``.../imu`` or
``.../imu/csv`` (the CSV form's own operation in the OpenAPI document). A 422 names the sample
index (or CSV line) and the field. A batch is committed all-or-nothing (202); timestamps also increase
across batches of one stream: a sample not after the last stored one is a 409, except a re-sent batch
whose samples are stored with the same values, which is counted as duplicates (store module docstring).

A body is bounded before it is parsed whole (``api.json_body``): over ``MAX_BATCH_BYTES`` it is a 413 from
its ``Content-Length`` (or once a chunked body passes it), and the sample past ``MAX_BATCH_SAMPLES`` is a
422 as soon as the parser reaches it (JSON element by element, CSV line by line). A repeated JSON key is a
422 naming it. Parsing a large batch takes a while, so it runs in a worker thread, as the store calls do.

Samples are stored whether or not the session's pipeline uses the stream; the acknowledgement's ``used``
and ``note`` say which (``service.session_setup.unused_samples_reason``: the IMU of a stereo-inertial
session is fused; a mono session's IMU, a mono-inertial one's, and odometry and GPS are not yet). The
session's worker reads every stored stream in time order with its frames (``worker.sample_feed``).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any, Final

import numpy as np
from fastapi import APIRouter, Request
from pydantic import BaseModel, ValidationError

from api.dependencies import Caller, State
from api.json_body import decode_json_array, read_body
from api.problems import ApiError, problem_responses
from api.routes_sessions import SessionId
from api.schemas import (
    GpsBatch,
    ImuBatch,
    OdometryBatch,
    SampleBatchAck,
    SampleColumns,
    SampleStream,
    SchemaError,
    imu_csv_columns,
    ns_to_seconds,
)
from api.schemas.common import MAX_BATCH_BYTES, MAX_BATCH_SAMPLES
from api.state import ServiceState
from slam_service.service.keys import Principal
from slam_service.service.session_setup import unused_samples_reason

JSON: Final = "application/json"
CSV: Final = "text/csv"
BATCH_MODELS: Final[dict[str, type[ImuBatch] | type[OdometryBatch] | type[GpsBatch]]] = {
    "imu": ImuBatch,
    "odometry": OdometryBatch,
    "gps": GpsBatch,
}
BODY_MODELS: Final[tuple[type[BaseModel], ...]] = tuple(BATCH_MODELS.values())
"""Request bodies parsed by these routes themselves: ``service_app`` adds them to the OpenAPI components."""

_CSV_EXAMPLE: Final = (
    "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]\n"
    "1403636579758555392,-0.0991,0.1445,0.0286,8.1477,-0.3759,-2.3973\n"
    "1403636579763555584,-0.0991,0.1424,0.0293,8.0333,-0.4085,-2.3973\n"
)


def _media_type(request: Request) -> str | None:
    value = request.headers.get("content-type")
    return None if value is None else value.split(";", 1)[0].strip().lower()


def _is_json(media: str | None) -> bool:
    return media is not None and (
        media == JSON or (media.startswith("application/") and media.endswith("+json"))
    )


def parse_json_batch(stream: SampleStream, body: bytes) -> SampleColumns:
    """A JSON batch of ``stream`` as columns; 422 naming each invalid sample index and field, a repeated
    key, or the sample past ``MAX_BATCH_SAMPLES`` (the rest of the body is not parsed)."""
    items = decode_json_array(body, MAX_BATCH_SAMPLES, f"{stream} samples")
    try:
        return BATCH_MODELS[stream].model_validate(items).columns()
    except ValidationError as e:
        raise ApiError.from_validation_error(e, ("body",)) from None


def parse_csv_batch(body: bytes) -> SampleColumns:
    """An IMU CSV body (EuRoC column order) as columns; 422 naming the line."""
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ApiError.unprocessable(
            f"the CSV body is not UTF-8 text (byte {e.start})", [{"loc": ["body"], "msg": str(e)}]
        ) from None
    try:
        return imu_csv_columns(text)
    except SchemaError as e:
        raise ApiError.from_schema_error(e) from None


def _body_doc(stream: SampleStream) -> dict[str, Any]:
    schema = {"$ref": f"#/components/schemas/{BATCH_MODELS[stream].__name__}"}
    return {"requestBody": {"required": True, "content": {JSON: {"schema": schema}}}}


# The CSV form is its own operation in the OpenAPI document (POST .../imu takes it too): a client generated
# from the document (openapi-python-client) cannot send a JSON array and a raw body through one function.
_CSV_BODY_DOC: Final = {
    "requestBody": {
        "required": True,
        "content": {
            CSV: {
                "schema": {
                    "type": "string",
                    "format": "binary",  # UTF-8 text, as octets: see api/openapi-client.yaml
                    "description": "EuRoC imu0/data.csv rows: timestamp [ns], gyro x y z [rad/s], accel x y z "
                    "[m/s^2]; '#' lines are skipped",
                },
                "example": _CSV_EXAMPLE,
            }
        },
    }
}


samples_router = APIRouter(tags=["samples"], responses=problem_responses(503))
"""The sample-batch routes (mounted under /v1)."""


async def ingest(
    request: Request, state: ServiceState, session_id: str, caller: Principal, stream: SampleStream
) -> SampleBatchAck:
    media = _media_type(request)
    accepted = [JSON, CSV] if stream == "imu" else [JSON]
    parse: Callable[[bytes], SampleColumns]
    if _is_json(media):
        parse = lambda body: parse_json_batch(stream, body)
    elif stream == "imu" and media == CSV:
        parse = parse_csv_batch
    else:
        raise ApiError.unsupported_media_type(media, accepted)
    record = await asyncio.to_thread(state.store.get_session, session_id, owner=caller.owner_key_id)
    body = await read_body(request, MAX_BATCH_BYTES, f"a batch of {stream} samples")
    columns = await asyncio.to_thread(parse, body)
    result = await asyncio.to_thread(
        state.store.append_samples, session_id, stream, columns.t_ns, columns.values
    )
    state.counters.batch(stream, result.appended, result.duplicates)
    aiding = record.setup.get("aiding") or {}
    unused = unused_samples_reason(
        record.sensor, stream, odometry=bool(aiding.get("odometry")), gps=bool(aiding.get("gps"))
    )
    return SampleBatchAck(
        session_id=session_id,
        stream=stream,
        appended=result.appended,
        duplicates=result.duplicates,
        t_first=ns_to_seconds(int(columns.t_ns[0])),
        t_last=ns_to_seconds(int(columns.t_ns[-1])),
        used=unused is None,
        note=unused,
        warnings=imu_gaps(columns, state.settings.imu_wait_s) if stream == "imu" and unused is None else [],
    )


def imu_gaps(columns: SampleColumns, horizon_s: float, most: int = 5) -> list[str]:
    """The gaps between consecutive IMU samples of a batch longer than the frames' wait for IMU: stored all
    the same (a dropout is data, and splitting the batch would not change it), and said in the answer."""
    dt = np.diff(columns.t_ns)
    at = np.flatnonzero(dt > horizon_s * 1e9)
    said = [
        f"IMU gap of {dt[i] * 1e-9:.3f} s between samples[{i}] (t = {columns.t_ns[i] * 1e-9:.9f} s) and "
        f"samples[{i + 1}], over the server's imu_wait_s of {horizon_s:g} s: frames in it are tracked without IMU"
        for i in at[:most]
    ]
    return said + ([f"and {len(at) - most} more such gaps"] if len(at) > most else [])


_RESPONSES: Final = problem_responses(404, 409, 413, 415)


def _add_route(path: str, name: str, stream: SampleStream, csv_only: bool, **doc: Any) -> None:
    async def endpoint(
        request: Request, session_id: SessionId, state: State, caller: Caller
    ) -> SampleBatchAck:
        media = _media_type(request)
        if csv_only and media != CSV:
            raise ApiError.unsupported_media_type(media, [CSV])
        return await ingest(request, state, session_id, caller, stream)

    samples_router.add_api_route(
        f"/sessions/{{session_id}}/{path}",
        endpoint,
        methods=["POST"],
        name=name,
        status_code=202,
        response_model=SampleBatchAck,
        responses=_RESPONSES,
        **doc,
    )


_add_route(
    "imu",
    "post_imu",
    "imu",
    False,
    summary="Append IMU samples (JSON, or CSV in EuRoC column order)",
    description="The JSON array below, or with `Content-Type: text/csv` the CSV body of POST .../imu/csv.",
    openapi_extra=_body_doc("imu"),
)
_add_route(
    "imu/csv",
    "post_imu_csv",
    "imu",
    True,
    summary="Append IMU samples as CSV in EuRoC column order (timestamps in exact nanoseconds)",
    openapi_extra=_CSV_BODY_DOC,
)
_add_route(
    "odometry",
    "post_odometry",
    "odometry",
    False,
    summary="Append wheel odometry samples",
    openapi_extra=_body_doc("odometry"),
)
_add_route("gps", "post_gps", "gps", False, summary="Append GPS fixes", openapi_extra=_body_doc("gps"))
