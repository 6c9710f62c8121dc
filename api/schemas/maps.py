"""``/v1/maps``: the maps finished sessions stored (``slam_service.service.maps``)."""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, ConfigDict, Field

from api.schemas.common import Id, ResponseModel
from slam_service.messages import SensorKind


class MapInfo(ResponseModel):
    """A map resource (``GET /v1/maps/{id}``): the final map a finished session stored; its file at
    ``GET /v1/maps/{id}/file``."""

    id: Id = Field(description="the map's id: the id of the session it came from")
    session_id: Id = Field(description="the finished session the map came from")
    sensor: SensorKind = Field(description="the sensor of the session (and of the sessions it fits)")
    keyframes: int = Field(ge=0, description="keyframes in the map")
    landmarks: int = Field(ge=0, description="landmarks in the map")
    observations: int = Field(ge=0, description="keyframe observations of the landmarks")
    size_bytes: int = Field(ge=0, description="size of the map file [bytes]")
    created_at: datetime = Field(description="when the session's finish stored it (UTC)")


class MapList(ResponseModel):
    """``GET /v1/maps``: the caller's maps, in the order of their sessions (oldest first). A finished
    session has a map only when its pipeline had a loop closer (stereo and RGB-D without odometry or GPS):
    the others are not listed."""

    maps: list[MapInfo] = Field(description="maps visible to the API key")


class MapListQuery(BaseModel):
    """Query of ``GET /v1/maps``."""

    model_config = ConfigDict(extra="forbid")
    limit: int = Field(100, ge=1, le=1000, description="at most this many maps")
