"""``POST /v1/sessions/{id}:finish``: finish a live session (AIP-136 custom method) as a long-running
operation (AIP-151), polled at ``GET /v1/operations/{id}`` as uploads are.

The request closes the session at once (later frames and samples: 409) and answers ``202`` with
``Location: /v1/operations/{id}`` and the operation; the operation runs the final global bundle
adjustment in the session's worker, stores the results before and after it, and succeeds with the
adjustment's report (``slam_service.service.finish``). Asked again, the same operation is answered (``200``)
-- also once it is done, so a client that lost the first answer finds the result -- unless it failed: then
a new one starts (``202``). A session with fewer than 2 keyframes is finished without an adjustment (the
response's ``note`` says why). A failed session, or one an upload is still filling, is a 409; another key's
session a 404, as every session route.

The operation runs in the upload runner (``api.routes_uploads``): without a session manager, 503.
"""

from __future__ import annotations

import asyncio
from typing import Annotated, Final

from fastapi import APIRouter, Depends, Response

from api.dependencies import Caller
from api.problems import problem_responses
from api.routes_sessions import SessionId
from api.routes_uploads import operation_location, operation_resource, upload_runner
from api.schemas import Operation
from slam_service.service.operations import OperationRunner

_LOCATION_HEADER: Final = {
    "Location": {"description": "path of the operation, /v1/operations/{id}", "schema": {"type": "string"}}
}

finish_router = APIRouter(tags=["sessions"], responses=problem_responses(503))
"""The finish route (mounted under /v1)."""


@finish_router.post(
    "/sessions/{session_id}:finish",
    status_code=202,
    response_model=Operation,
    summary="Finish a live session: close it, run the final bundle adjustment, store the final trajectory",
    description=(
        "A long-running operation (kind `finish`): poll `GET /v1/operations/{id}` until `done`. The session "
        "is closed at once: frames and samples sent later are refused with a 409, so the result covers "
        "the frames stored before the request. The operation runs the final global bundle adjustment "
        "over every keyframe and landmark, as `slam-service run --final-ba` does (none with fewer than 2 "
        "keyframes: `response.note` says why), stores the trajectory before (`stage=online`) and after "
        "it (`stage=final`), sends a `finished` event and succeeds with the adjustment's report "
        "(`response.final_ba`). Idempotent: asked again, the session's operation is answered with a 200 "
        "(a failed one is started again, 202). A worker killed during the adjustment is restarted and the "
        "adjustment run again on the same frames; an operation the server stopped during resumes at its "
        "next start. 409 for a failed session or one an upload is still filling."
    ),
    responses={
        200: {"description": "the session's finish operation, requested before", "model": Operation},
        202: {"description": "Accepted: poll the operation", "headers": _LOCATION_HEADER},
        **problem_responses(404, 409),
    },
)
async def finish_session(
    session_id: SessionId,
    response: Response,
    caller: Caller,
    runner: Annotated[OperationRunner, Depends(upload_runner)],
) -> Operation:
    record, created = await asyncio.to_thread(runner.finish, session_id, owner=caller.owner_key_id)
    response.status_code = 202 if created else 200
    response.headers["Location"] = operation_location(record.id)
    return operation_resource(record)
