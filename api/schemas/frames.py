"""``PUT /v1/sessions/{id}/frames/{seq}``: the multipart parts a sensor takes and the acknowledgement."""

from __future__ import annotations

from typing import Final, Literal

from pydantic import Field

from api.schemas.common import (
    Id,
    ResponseModel,
)

#: The largest frame seq: 2^53 - 1, so that every JSON parser (JavaScript's numbers are doubles) reads a
#: seq exactly. Live frames come in increasing seq: a client numbers them 0, 1, 2, ...
MAX_SEQ: Final = 2**53 - 1

#: Multipart parts of ``PUT /v1/sessions/{id}/frames/{seq}`` by sensor (``image`` is the left camera).
FRAME_PARTS: Final[dict[str, tuple[str, ...]]] = {
    "mono": ("image",),
    "mono-inertial": ("image",),
    "stereo": ("image", "right"),
    "stereo-inertial": ("image", "right"),
    "rgbd": ("image", "depth"),
    "rgbd-inertial": ("image", "depth"),
}


# ------------------------------------------------------------------------------------------ frames
class FrameAck(ResponseModel):
    """202 of ``PUT /v1/sessions/{id}/frames/{seq}``: the frame's bytes are fsynced and its row committed."""

    session_id: Id
    seq: int = Field(ge=0, le=MAX_SEQ, description="frame sequence number (the path's {seq})")
    t: float = Field(description="timestamp [s]")
    t_ns: int = Field(ge=0, description="timestamp [ns], exact")
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$", description="content hash of the frame's parts")
    parts: dict[Literal["image", "right", "depth"], int] = Field(
        description="stored parts and their sizes [bytes]"
    )
    duplicate: bool = Field(
        description="true when this seq was already stored with the same bytes (no effect)"
    )
