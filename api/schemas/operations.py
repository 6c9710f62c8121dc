"""``POST /v1/uploads``, ``POST /v1/sessions/{id}:finish`` and ``/v1/operations/{id}``: long-running
operations (AIP-151, AIP-193): a batch upload, the finish of a live session."""

from __future__ import annotations

from datetime import datetime
from enum import IntEnum
from typing import Annotated, Literal

from pydantic import Field, model_validator

from api.schemas.common import (
    Id,
    OperationStage,
    OperationState,
    RequestModel,
    ResponseModel,
    SchemaError,
    SequenceFormat,
)
from slam_service.messages import SensorKind


# --------------------------------------------------------------------------------------- operations
class RpcCode(IntEnum):
    """google.rpc.Code values used in ``Operation.error.code`` (AIP-193)."""

    CANCELLED = 1
    UNKNOWN = 2
    INVALID_ARGUMENT = 3
    DEADLINE_EXCEEDED = 4
    NOT_FOUND = 5
    ALREADY_EXISTS = 6
    PERMISSION_DENIED = 7
    RESOURCE_EXHAUSTED = 8
    FAILED_PRECONDITION = 9
    ABORTED = 10
    OUT_OF_RANGE = 11
    UNIMPLEMENTED = 12
    INTERNAL = 13
    UNAVAILABLE = 14
    DATA_LOSS = 15
    UNAUTHENTICATED = 16


class UploadOptions(RequestModel):
    """Form fields of ``POST /v1/uploads`` besides the files ``archive`` and optional ``camera`` (camera.yaml)."""

    sensor: SensorKind = Field(description="which streams of the sequence to use")
    format: SequenceFormat = Field(
        "auto", description="auto (detected from the layout) | tum | euroc | kitti"
    )
    odometry: bool = Field(False, description="fuse the sequence's wheel odometry (odometry.csv), any sensor")
    gps: bool = Field(False, description="fuse the sequence's GPS fixes (gps.csv); mono needs odometry too")


IdempotencyKey = Annotated[str, Field(pattern=r"^[\x21-\x7e]{1,255}$", description="1-255 printable ASCII")]


class OperationMetadata(ResponseModel):
    """Progress of a long-running operation."""

    kind: Literal["upload", "finish"] = Field(
        "upload",
        description="what the operation does: upload (POST /v1/uploads) | finish (POST /v1/sessions/{id}:finish)",
    )
    state: OperationState = Field(description="pending | running | succeeded | failed | cancelled")
    stage: OperationStage = Field(
        description="queued | unpacking | tracking | optimizing | exporting | finished"
    )
    frames_total: int | None = Field(
        None, ge=0, description="frames in the sequence, once known (finish: the session's stored frames)"
    )
    frames_done: int = Field(0, ge=0, description="frames processed")
    fps: float | None = Field(None, ge=0.0, description="recent processing rate [frames/s]")
    session_id: Id | None = Field(
        None, description="the session being built, once created (its events are live)"
    )
    sensor: SensorKind = Field(description="the sensor setup the sequence is run with")
    format: Literal["tum", "euroc", "kitti"] | None = Field(
        None, description="sequence format, once detected"
    )
    cancel_requested: bool = Field(False, description="POST :cancel was received; the operation stops soon")
    create_time: datetime = Field(description="when the operation was created (UTC)")
    update_time: datetime = Field(description="when the metadata last changed (UTC)")

    @model_validator(mode="after")
    def _progress(self) -> OperationMetadata:
        if self.frames_total is not None and self.frames_done > self.frames_total:
            raise SchemaError(f"frames_done {self.frames_done} exceeds frames_total {self.frames_total}")
        return self


class FinalBundleAdjustment(ResponseModel):
    """The final global bundle adjustment of a finished session: what ``slam-service run --final-ba``
    writes to report.json's ``final_ba``."""

    method: str = Field(description="the optimizer (gtsam's LM, GN or Dogleg)")
    cost_before: float = Field(description="gtsam's 0.5 sum of robust whitened squares, before")
    cost_after: float = Field(description="the same, after")
    rms_px_before: float = Field(description="RMS reprojection residual per axis [px], before")
    rms_px_after: float = Field(description="the same, after")
    iterations: int = Field(ge=0, description="optimizer iterations")
    time_s: float = Field(ge=0.0, description="time the adjustment took [s]")
    status: str = Field(description="ok, or the gtsam error it recovered from")


class OperationResult(ResponseModel):
    """What a successful operation produced: an upload's session; a finish's session with the final
    bundle adjustment (``final_ba``, null when none ran: ``note`` says why)."""

    session_id: Id = Field(description="the session holding the trajectory, map, events and metrics")
    frames: int | None = Field(None, ge=0, description="finish: frames the session's pipeline processed")
    keyframes: int | None = Field(None, ge=0, description="finish: the session's keyframes")
    final_ba: FinalBundleAdjustment | None = Field(
        None, description="finish: the final bundle adjustment; null when none ran"
    )
    note: str | None = Field(
        None, description="finish: why no final bundle adjustment ran (fewer than 2 keyframes)"
    )


class OperationError(ResponseModel):
    """Why an operation failed or was cancelled (google.rpc.Status)."""

    code: int = Field(
        ge=1, le=16, description="google.rpc.Code: 1 cancelled, 3 invalid argument, 13 internal, ..."
    )
    message: str = Field(description="what went wrong, for people")


class Operation(ResponseModel):
    """A long-running operation (AIP-151): poll ``GET /v1/operations/{id}`` until ``done``."""

    name: str = Field(pattern=r"^operations/[A-Za-z0-9_-]{1,64}$", description="operations/{id}")
    done: bool = Field(description="false while running; then exactly one of response and error is set")
    metadata: OperationMetadata = Field(description="progress")
    response: OperationResult | None = Field(None, description="the result, once succeeded")
    error: OperationError | None = Field(
        None, description="why it failed or that it was cancelled, once done"
    )

    @model_validator(mode="after")
    def _outcome(self) -> Operation:
        if self.done != (self.metadata.state in ("succeeded", "failed", "cancelled")):
            raise SchemaError(f"done={self.done} contradicts state {self.metadata.state!r}")
        if (self.response is not None) != (self.metadata.state == "succeeded"):
            raise SchemaError("response is set exactly when the operation succeeded")
        if (self.error is not None) != (self.metadata.state in ("failed", "cancelled")):
            raise SchemaError("error is set exactly when the operation failed or was cancelled")
        return self

    @property
    def id(self) -> str:
        return self.name.removeprefix("operations/")
