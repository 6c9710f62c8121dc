"""``GET /v1/sessions/{id}/events``: the Server-Sent Event types, one model each (discriminated by ``type``)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from api.schemas.common import (
    Matrix4,
    ResponseModel,
    SessionState,
    TrackingState,
)


# ------------------------------------------------------------------------------------------- events
class _Event(ResponseModel):
    id: int = Field(ge=1, description="event id (also the SSE `id:` line); resume with Last-Event-ID")


class PoseEvent(_Event):
    """A tracked frame's pose."""

    type: Literal["pose"] = Field("pose", description="event type (also the SSE `event:` line)")
    seq: int = Field(ge=0, description="frame sequence number")
    t: float = Field(description="timestamp [s]")
    tracking: Literal["ok", "weak", "lost", "inertial"] = Field(description="tracking state of this frame")
    T_w_c: Matrix4 = Field(description="camera -> world, 4 rows of 4")
    imu_covered: bool | None = Field(
        None,
        description="a session that fuses the IMU: whether IMU samples covered the frame's timestamp when it "
        "was tracked (false: none came within the server's imu_wait_s, the frame was tracked with the IMU "
        "stored by then); null: the session fuses no IMU",
    )


class KeyframeEvent(_Event):
    """A new keyframe, or the optimised pose of an existing one."""

    type: Literal["keyframe"] = Field("keyframe", description="event type (also the SSE `event:` line)")
    kf_id: int = Field(ge=0, description="keyframe id")
    seq: int = Field(ge=0, description="frame the keyframe was made from")
    t: float = Field(description="timestamp [s]")
    T_w_c: Matrix4 = Field(description="camera -> world after the latest optimisation")
    landmarks: int = Field(ge=0, description="landmarks the keyframe observed when it was made")


class TrackingEvent(_Event):
    """A change of tracking state."""

    type: Literal["tracking"] = Field("tracking", description="event type (also the SSE `event:` line)")
    state: TrackingState = Field(description="the new tracking state")
    reason: str | None = Field(None, description="why (for weak / lost)")
    seq: int | None = Field(None, ge=0, description="frame at which the state changed")


class FrameErrorEvent(_Event):
    """An acknowledged frame its worker could not process (e.g. not decodable): the session goes on
    without it, the trajectory leaves it out and the session lists it in ``rejected_frames``."""

    type: Literal["frame_error"] = Field("frame_error", description="event type (also the SSE `event:` line)")
    seq: int = Field(ge=0, description="the rejected frame's sequence number")
    reason: str = Field(description="why the frame could not be processed")


class SamplesEvent(_Event):
    """Samples stored after a later frame was tracked reached the pipeline before frame ``seq``: it keeps
    them for its next keyframe, or (``dropped``) they are older than what it already optimised; they stay
    stored either way."""

    type: Literal["samples"] = Field("samples", description="event type (also the SSE `event:` line)")
    seq: int = Field(ge=0, description="the frame before which they reached the pipeline")
    stream: Literal["imu", "odometry", "gps"] = Field(description="the sample stream")
    late: int = Field(ge=1, description="samples older than a frame already tracked")
    dropped: int = Field(ge=0, description="of those, samples the pipeline could not take any more")
    reason: str = Field(description="what happened to them")


class LoopEvent(_Event):
    """The session closed a loop: keyframe ``kf_id`` found the place of the older ``loop_kf_id`` and the
    map was corrected (re-read the trajectory; the next keyframe event carries the moved keyframes)."""

    type: Literal["loop"] = Field("loop", description="event type (also the SSE `event:` line)")
    seq: int = Field(ge=0, description="the frame whose keyframe closed the loop")
    t: float = Field(description="timestamp of that keyframe [s]")
    kf_id: int = Field(ge=0, description="the keyframe that closed the loop")
    loop_kf_id: int = Field(ge=0, description="the older keyframe whose place it found")
    loop_t: float = Field(description="timestamp of the older keyframe [s]")
    inliers: int = Field(
        ge=0, description="landmarks of the older place matched (after the search by projection)"
    )
    fused: int = Field(ge=0, description="landmarks fused into older ones")
    correction_m: float = Field(ge=0, description="how far the keyframe moved [m]")
    correction_deg: float = Field(ge=0, description="how far it turned [deg]")


class FinishedEvent(_Event):
    """The session was finished (POST :finish): its final trajectory is stored (``trajectory?stage=final``)
    and it takes no more frames; a ``session`` event (closed) follows and ends the stream."""

    type: Literal["finished"] = Field("finished", description="event type (also the SSE `event:` line)")
    operation_id: str = Field(description="the finish operation (GET /v1/operations/{id})")
    frames: int = Field(ge=0, description="frames the session's pipeline processed")
    keyframes: int = Field(ge=0, description="the session's keyframes")
    bundle_adjustment: bool = Field(description="whether the final bundle adjustment ran")
    note: str | None = Field(None, description="why it did not (fewer than 2 keyframes)")


class SessionEvent(_Event):
    """A change of the session's state; the stream ends after closed / failed."""

    type: Literal["session"] = Field("session", description="event type (also the SSE `event:` line)")
    state: SessionState = Field(description="the new session state")
    detail: str | None = Field(None, description="why a session failed, or the operation that finished it")


Event = Annotated[
    PoseEvent
    | KeyframeEvent
    | TrackingEvent
    | FrameErrorEvent
    | SamplesEvent
    | LoopEvent
    | FinishedEvent
    | SessionEvent,
    Field(discriminator="type"),
]
